//! `options.bone_lengths` through the real server: `"fit"` pulls every frame's
//! bones towards their median length (their spread over the request shrinks),
//! given lengths are met within the joints' uncertainty, and requests the prior
//! cannot serve are refused with the field to blame.

mod common;

use common::{coco_pose, post_json, ring_cameras, views_of, Server, COCO_17};
use serde_json::{json, Value};

const LEFT_HIP: usize = 11;
const LEFT_KNEE: usize = 13;

/// 12 frames of the COCO body whose left knee keypoint wanders ±40 mm along the thigh.
fn request(cameras: &[Value], options: Value) -> Value {
    let frames: Vec<Value> = (0..12)
        .map(|f| {
            let mut pose = coco_pose(f % 3);
            let wobble = 40.0 * ((f as f64) * 1.3).sin();
            for (axis, value) in pose[LEFT_KNEE].iter_mut().enumerate() {
                let along = pose_axis(&coco_pose(f % 3), axis);
                *value += wobble * along;
            }
            json!({"views": views_of(cameras, &pose)})
        })
        .collect();
    json!({"cameras": cameras, "joints": COCO_17, "frames": frames, "options": options})
}

/// The unit thigh direction's component on `axis`.
fn pose_axis(pose: &[[f64; 3]], axis: usize) -> f64 {
    let d: Vec<f64> = (0..3)
        .map(|i| pose[LEFT_KNEE][i] - pose[LEFT_HIP][i])
        .collect();
    let n = d.iter().map(|v| v * v).sum::<f64>().sqrt();
    d[axis] / n
}

fn thighs(body: &Value) -> Vec<f64> {
    body["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .filter_map(|f| {
            let p = |j: usize| -> Option<Vec<f64>> {
                f["keypoints3d"][j]
                    .as_array()
                    .map(|a| a.iter().filter_map(Value::as_f64).collect())
            };
            let (a, b) = (p(LEFT_HIP)?, p(LEFT_KNEE)?);
            Some((0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt())
        })
        .collect()
}

fn spread(v: &[f64]) -> f64 {
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

#[tokio::test]
async fn fitted_bone_lengths_steady_the_thigh_and_bad_requests_are_refused() {
    let server = Server::start();
    let cameras = ring_cameras(4);
    let (status, plain) = post_json(
        &server,
        "/v1/triangulate",
        &request(&cameras, json!({"method": "mle"})),
    )
    .await;
    assert_eq!(status, 200, "{plain}");
    let (status, fitted) = post_json(
        &server,
        "/v1/triangulate",
        &request(&cameras, json!({"method": "mle", "bone_lengths": "fit"})),
    )
    .await;
    assert_eq!(status, 200, "{fitted}");
    let (before, after) = (thighs(&plain), thighs(&fitted));
    assert_eq!(before.len(), 12);
    assert!(
        spread(&after) < 0.5 * spread(&before),
        "{before:?} → {after:?}"
    );

    let mut given = before.clone();
    given.sort_by(f64::total_cmp);
    let target = given[0] - 30.0;
    let (status, body) = post_json(
        &server,
        "/v1/triangulate",
        &request(
            &cameras,
            json!({"method": "mle", "bone_lengths": {"left_thigh": target}}),
        ),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    assert!(
        thighs(&body).iter().all(|l| *l < given[0]),
        "every thigh moved towards {target}"
    );

    for (options, field) in [
        (
            json!({"method": "dlt", "bone_lengths": "fit"}),
            "options.bone_lengths",
        ),
        (
            json!({"method": "mle", "bone_lengths": {"tail": 300}}),
            "options.bone_lengths.tail",
        ),
        (
            json!({"method": "mle", "bone_lengths": {"left_thigh": -1}}),
            "options.bone_lengths.left_thigh",
        ),
    ] {
        let (status, body) =
            post_json(&server, "/v1/triangulate", &request(&cameras, options)).await;
        assert_eq!(status, 422, "{body}");
        assert_eq!(body["error"]["field"], field, "{body}");
    }
    let (status, body) = post_json(
        &server,
        "/v1/triangulate",
        &request(&cameras, json!({"method": "mle", "bone_lengths": "guess"})),
    )
    .await;
    assert!(status == 400 || status == 422, "{status} {body}");
}
