//! The viewer through the real server: `GET /v1/viewer` gives the page that
//! opens a result file, `POST /v1/viewer` the page with a posted
//! `/v1/triangulate` result, its cameras and the fitted skeleton embedded;
//! results that do not match their joints, unknown rigs and skeletons that
//! cannot be fitted are refused with the reason.

mod common;

use common::{coco_pose, post_json, ring_cameras, views_of, Server, COCO_17};
use serde_json::{json, Value};

async fn post_page(server: &Server, body: &Value) -> (u16, String, String) {
    let response = reqwest::Client::new()
        .post(server.url("/v1/viewer"))
        .json(body)
        .send()
        .await
        .expect("POST");
    let status = response.status().as_u16();
    let kind = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    (status, kind, response.text().await.unwrap_or_default())
}

/// A `/v1/triangulate` answer for 6 frames of the COCO body seen by 4 cameras.
async fn solved(server: &Server, cameras: &[Value]) -> Value {
    let frames: Vec<Value> = (0..6)
        .map(|f| json!({"views": views_of(cameras, &coco_pose(f))}))
        .collect();
    let request = json!({"cameras": cameras, "joints": COCO_17, "frames": frames, "options": {"method": "mle"}});
    let (status, body) = post_json(server, "/v1/triangulate", &request).await;
    assert_eq!(status, 200, "{body}");
    body
}

#[tokio::test]
async fn the_viewer_pages_embed_a_posted_result_and_make_no_requests() {
    let server = Server::start();
    let cameras = ring_cameras(4);
    let result = solved(&server, &cameras).await;

    let empty = reqwest::get(server.url("/v1/viewer")).await.expect("GET");
    assert_eq!(empty.status(), 200);
    let page = empty.text().await.expect("text");
    assert!(page.contains(">null</script>"), "no result embedded");
    assert!(
        page.contains("default-src 'none'"),
        "the page may not fetch anything"
    );

    let body = json!({"result": result, "cameras": cameras, "name": "lab take", "skeleton": "fit", "frame_rate": 25});
    let (status, kind, page) = post_page(&server, &body).await;
    assert_eq!(status, 200, "{page}");
    assert!(kind.starts_with("text/html"), "{kind}");
    for needle in [
        "\"name\":\"lab take\"",
        "\"frame_rate\":25.0",
        "\"fitted\":",
        "\"cameras\":[{\"name\":",
    ] {
        assert!(page.contains(needle), "{needle} missing");
    }
}

#[tokio::test]
async fn results_that_do_not_fit_their_joints_unknown_rigs_and_unfittable_skeletons_are_refused() {
    let server = Server::start();
    let cameras = ring_cameras(4);
    let result = solved(&server, &cameras).await;

    let mut ragged = result.clone();
    ragged["frames"][2]["keypoints3d"]
        .as_array_mut()
        .expect("points")
        .pop();
    let (status, body) = post_json(&server, "/v1/viewer", &json!({"result": ragged})).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "result.frames[2].keypoints3d");

    let (status, body) = post_json(
        &server,
        "/v1/viewer",
        &json!({"result": result, "rig": "nope"}),
    )
    .await;
    // As in /v1/triangulate: a rig the request names but nobody registered is a bad field.
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "rig");

    let (status, body) = post_json(
        &server,
        "/v1/viewer",
        &json!({"result": result, "frame_rate": 0}),
    )
    .await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "frame_rate");

    // Two joints are no skeleton: "auto" draws without one, "fit" says why not.
    let two = json!({"joints": ["left_hip", "right_hip"], "units": "mm", "method": "mle",
        "frames": [{"keypoints3d": [[0, 0, 900], [0, 200, 900]], "covariance": [null, null],
                    "reprojection_error_px": [null, null], "views_used": [[], []]}]});
    let (status, _, page) = post_page(&server, &json!({"result": two})).await;
    assert_eq!(status, 200, "{page}");
    assert!(!page.contains("\"fitted\":"));
    let (status, body) = post_json(
        &server,
        "/v1/viewer",
        &json!({"result": two, "skeleton": "fit"}),
    )
    .await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "skeleton");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .contains("left_knee"),
        "{body}"
    );
}
