//! `/v1/poses` with `options.estimator` naming an `rle` model served from an extra
//! models folder (`--extra-models`): the contract fixture `tests/fixtures/rle`
//! (random weights, so only the plumbing is judged): person boxes from BlazePose or
//! from the request, the served keypoints equal to the estimator's in process, the
//! 3D stage;
//! unknown names and a model in two folders are refused.

mod common;

use base64::Engine;
use common::{repo_root, run_to_exit, Server, ServerOptions, COCO_17};
use serde_json::{json, Value};

const RIG: &str = "s00";
const RLE: &str = "hrnet-rle-fixture";

fn server() -> Server {
    Server::start_with(
        ServerOptions {
            models: Some(repo_root().join("models")),
            ..Default::default()
        }
        .arg("--extra-models", "tests/fixtures/rle"),
    )
}

fn view(camera: usize, bbox: Option<[f64; 4]>) -> Value {
    let path = repo_root().join(format!("tests/fixtures/blazepose/cam0{camera}_f050.jpg"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut v = json!({"camera": format!("cam_0{camera}"),
                       "image": base64::engine::general_purpose::STANDARD.encode(bytes)});
    if let Some(bbox) = bbox {
        v["bbox"] = json!(bbox);
    }
    v
}

async fn post(server: &Server, body: &Value) -> (u16, Value) {
    common::post_json(server, "/v1/poses", body).await
}

/// The fixture estimator's keypoints on camera `camera`'s frame and `bbox`, in process.
async fn in_process(camera: usize, bbox: [f64; 4]) -> Vec<[f64; 2]> {
    let library = upose3d::runtime::locate_ort_library(None).expect("ONNX Runtime");
    let environment = upose3d::runtime::init_ort(&library).expect("ONNX Runtime");
    let options = upose3d::models::RegistryOptions {
        intra_threads: 1,
        pool_size: 1,
    };
    let registry = upose3d::models::ModelRegistry::load_dir(
        &environment,
        &repo_root().join("tests/fixtures/rle"),
        &options,
    )
    .expect("fixture models");
    let estimator = upose3d::estimator::RleEstimator::from_registry(&registry, Some(RLE))
        .expect("rle")
        .expect("the fixture");
    let path = repo_root().join(format!("tests/fixtures/blazepose/cam0{camera}_f050.jpg"));
    let image = image::open(&path).expect("JPEG").to_rgb8();
    let poses = estimator
        .estimate(&[(std::sync::Arc::new(image), bbox)])
        .await
        .expect("inference");
    poses[0].iter().map(|k| [k.xy.x, k.xy.y]).collect()
}

#[tokio::test]
async fn an_rle_estimator_serves_poses_on_blazepose_boxes_or_given_boxes() {
    let server = server();
    server.wait_ready().await;
    common::register_s00_rig(&server, RIG).await;

    // Boxes from BlazePose (detector on this first frame).
    let body = json!({"rig": RIG, "frames": [{"views": (1..=4).map(|c| view(c, None)).collect::<Vec<_>>()}],
                      "options": {"estimator": RLE, "return_2d": true}});
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["joints"], json!(COCO_17));
    let views = out["views_2d"][0].as_array().expect("views_2d");
    assert_eq!(views.len(), 4);
    for v in views {
        let keypoints = v["keypoints"].as_array().unwrap();
        assert_eq!(keypoints.len(), 17);
        assert_eq!(v["crop"], "detector", "{v}");
        for s in v["sigma"].as_array().unwrap() {
            assert!(s[0].as_f64().unwrap() > 0.0 && s[1].as_f64().unwrap() > 0.0);
        }
        // A person box from the BlazePose keypoints.
        let [w, h] = [2, 3].map(|i| v["bbox"][i].as_f64().unwrap());
        assert!(w > 50.0 && h > 50.0, "{}", v["bbox"]);
    }
    assert_eq!(
        out["frames"][0]["keypoints3d"].as_array().unwrap().len(),
        17
    );

    // A given box is used as it is: one view, so no mirror check can relabel it;
    // its keypoints are exactly what the estimator gives on that box in process.
    let bbox = [700.0, 150.0, 400.0, 800.0];
    let body = json!({"rig": RIG, "frames": [{"views": [view(1, Some(bbox))]}],
                      "options": {"estimator": RLE, "return_2d": true}});
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    let v = &out["views_2d"][0][0];
    assert_eq!(v["crop"], "box");
    assert_eq!(v["bbox"], json!(bbox));
    let expected = in_process(1, bbox).await;
    for (j, (p, e)) in v["keypoints"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&expected)
        .enumerate()
    {
        for axis in 0..2 {
            let d = (p[axis].as_f64().unwrap() - e[axis]).abs();
            assert!(d < 1e-6, "joint {j}: served {p}, in process {e:?}");
        }
    }

    // Unknown names list what is served.
    let body = json!({"rig": RIG, "frames": [{"views": [view(1, None)]}], "options": {"estimator": "hrnet-w99"}});
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 422, "{out}");
    let message = out["error"]["message"].as_str().unwrap_or_default();
    assert!(
        message.contains(RLE) && message.contains("blazepose"),
        "{message}"
    );
}

#[test]
fn a_model_in_two_folders_is_a_start_up_error() {
    let models = repo_root().join("tests/fixtures/rle");
    let (status, output) = run_to_exit(&models, &[], &["--extra-models", "tests/fixtures/rle"]);
    assert!(!status.success());
    assert!(
        output.contains(RLE) && output.contains("in both"),
        "{output}"
    );
}
