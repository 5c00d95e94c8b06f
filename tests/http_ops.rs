//! The ops surface of the real server: health, readiness after warm-up, models,
//! metrics (parsed as Prometheus text), stats, OpenAPI, request ids, JSON errors
//! for unknown routes and methods, and start-up failures that name their fix.

mod common;

use common::{fixture_models, run_to_exit, Server};
use serde_json::Value;

#[tokio::test]
async fn becomes_ready_after_loading_and_warming_up_the_models() {
    let server = Server::start();
    let waited = server.wait_ready().await;
    assert!(waited.as_secs() < 60);
    let client = reqwest::Client::new();
    for path in [
        "/health/live",
        "/v2/health/live",
        "/health/ready",
        "/v2/health/ready",
    ] {
        let r = client.get(server.url(path)).send().await.expect("request");
        assert_eq!(r.status(), 200, "{path}");
    }
    let (_, ready) = server.get_json("/health/ready").await;
    assert_eq!(ready["models"], 2);

    let (_, models) = server.get_json("/v1/models").await;
    let names: Vec<&str> = models["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["fixture-compiler", "fixture-estimator"]);
    let compiler = &models["models"][0];
    assert_eq!(compiler["metadata"]["kind"], "compiler");
    assert_eq!(compiler["metadata"]["details"]["window"], 3);
    assert_eq!(compiler["inputs"][0]["name"], "points");
    assert!(compiler["warm_up_ms"].as_f64().unwrap() >= 0.0);
}

#[tokio::test]
async fn unknown_routes_and_methods_get_json_errors() {
    let server = Server::start();
    let client = reqwest::Client::new();
    let (status, body) = server.get_json("/v1/nothing-here").await;
    assert_eq!(status, 404);
    assert_eq!(body["error"]["code"], "not_found");

    let r = client
        .post(server.url("/health/live"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 405);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "method_not_allowed");
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("method"));
}

#[tokio::test]
async fn request_ids_are_echoed_or_generated() {
    let server = Server::start();
    let client = reqwest::Client::new();
    let r = client
        .get(server.url("/health/live"))
        .header("x-request-id", "take-42-frame-7")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["x-request-id"], "take-42-frame-7");
    let r = client.get(server.url("/health/live")).send().await.unwrap();
    let generated = r.headers()["x-request-id"].to_str().unwrap().to_string();
    assert_eq!(generated.len(), 36, "a UUID: {generated}");
}

#[tokio::test]
async fn metrics_parse_as_prometheus_text_and_hold_the_request_histogram() {
    let server = Server::start();
    server.wait_ready().await;
    let client = reqwest::Client::new();
    client
        .get(server.url("/v1/does-not-exist"))
        .send()
        .await
        .unwrap();
    let r = client.get(server.url("/metrics")).send().await.unwrap();
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let text = r.text().await.unwrap();
    let lines = text.lines().map(|l| Ok(l.to_string()));
    let scrape = prometheus_parse::Scrape::parse(lines).expect("valid Prometheus text");
    let ready_count = scrape
        .samples
        .iter()
        .find(|s| {
            s.metric == "upose3d_request_duration_seconds_count"
                && s.labels.get("route") == Some("/health/ready")
                && s.labels.get("status") == Some("200")
        })
        .expect("histogram of /health/ready");
    assert!(
        matches!(ready_count.value, prometheus_parse::Value::Untyped(v) | prometheus_parse::Value::Counter(v) if v >= 1.0)
            || matches!(ready_count.value, prometheus_parse::Value::Histogram(_))
    );
    assert!(scrape
        .samples
        .iter()
        .any(|s| s.metric == "upose3d_requests_in_flight"));
    assert!(scrape
        .samples
        .iter()
        .any(|s| s.metric == "upose3d_errors_total" && s.labels.get("code") == Some("not_found")));
    assert!(scrape.docs.contains_key("upose3d_request_duration_seconds"));
}

#[tokio::test]
async fn stats_report_percentiles_per_route() {
    let server = Server::start();
    server.wait_ready().await;
    let client = reqwest::Client::new();
    for _ in 0..5 {
        client.get(server.url("/health/live")).send().await.unwrap();
    }
    let (_, stats) = server.get_json("/v1/stats").await;
    let live = &stats["routes"]["/health/live"];
    assert_eq!(live["last_1000"]["count"], 5);
    assert_eq!(live["last_60s"]["count"], 5);
    assert!(
        live["last_60s"]["p99_ms"].as_f64().unwrap()
            >= live["last_60s"]["p50_ms"].as_f64().unwrap()
    );
}

#[tokio::test]
async fn openapi_lists_every_route() {
    let server = Server::start();
    let (_, doc) = server.get_json("/openapi.json").await;
    assert!(doc["openapi"].as_str().unwrap().starts_with('3'));
    for path in [
        "/health/live",
        "/health/ready",
        "/v2/health/ready",
        "/metrics",
        "/v1/stats",
        "/v1/models",
        "/v1/sessions",
        "/v1/sessions/{id}",
        "/v1/sessions/{id}/frames",
    ] {
        assert!(
            doc["paths"].get(path).is_some(),
            "{path} missing from /openapi.json"
        );
    }
}

#[test]
fn a_model_with_invalid_metadata_stops_the_server_with_its_name() {
    let dir = fixture_models().join("broken");
    let (status, output) = run_to_exit(&dir, &[], &[]);
    assert!(!status.success());
    assert!(
        output.contains("fixture-no-license") && output.contains("license"),
        "{output}"
    );
}

#[test]
fn a_missing_onnx_runtime_names_the_setup_command() {
    let (status, output) = run_to_exit(
        &fixture_models(),
        &[("UPOSE3D_ORT_LIB", "/nonexistent/libonnxruntime.so")],
        &[],
    );
    assert!(!status.success());
    assert!(output.contains("scripts/setup-ort.sh"), "{output}");
}

#[tokio::test]
async fn readiness_is_503_with_a_json_error_until_every_model_is_warm() {
    // The shipped models with many sessions take a while to load and warm up.
    let options = common::ServerOptions {
        models: Some(common::repo_root().join("models")),
        ..Default::default()
    }
    .arg("--pool-size", "6");
    let server = Server::start_with(options);
    let client = reqwest::Client::new();
    let (status, body) = server.get_json("/health/ready").await;
    assert_eq!(status, 503);
    assert_eq!(body["error"]["code"], "not_ready");
    let r = client
        .get(server.url("/v2/health/ready"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(
        client
            .get(server.url("/health/live"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    server.wait_ready().await;
    let (_, models) = server.get_json("/v1/models").await;
    let kinds: Vec<&str> = models["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["metadata"]["kind"].as_str().unwrap())
        .collect();
    assert_eq!(
        kinds,
        ["detector", "estimator2d", "compiler"],
        "the shipped BlazePose pair and the compiler"
    );
}
