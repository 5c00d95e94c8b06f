//! The tests' and benches' gRPC client side: the JSON bodies of the HTTP API
//! (the README examples, the harness's frames) as protobuf messages, written
//! independently of the server's own conversion (`upose3d::api::grpc::convert`)
//! so that a test through both checks one against the other; and a channel to a
//! test server.

use serde_json::Value;
use tonic::transport::{Channel, Endpoint};
use upose3d::api::grpc::pb;

use super::{repo_root, Server};

pub fn f64s(value: &Value) -> Vec<f64> {
    let mut out = Vec::new();
    flatten(value, &mut out);
    out
}

pub fn flatten(value: &Value, out: &mut Vec<f64>) {
    match value {
        Value::Array(items) => items.iter().for_each(|v| flatten(v, out)),
        Value::Number(n) => out.push(n.as_f64().expect("a number")),
        _ => {}
    }
}

pub fn strings(value: &Value) -> Vec<String> {
    value
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|s| s.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

pub fn camera(c: &Value) -> pb::Camera {
    pb::Camera {
        name: c["name"].as_str().expect("name").into(),
        width: c["width"].as_u64().expect("width") as u32,
        height: c["height"].as_u64().expect("height") as u32,
        k: f64s(&c["K"]),
        distortion: c.get("distortion").map(|d| pb::Distortion {
            model: d["model"].as_str().unwrap_or("none").into(),
            coefficients: f64s(&d["coefficients"]),
        }),
        r: f64s(&c["R"]),
        rvec: f64s(&c["rvec"]),
        t: f64s(&c["t"]),
        units: c["units"].as_str().map(String::from),
    }
}

pub fn cameras(request: &Value) -> Vec<pb::Camera> {
    request["cameras"]
        .as_array()
        .map(|list| list.iter().map(camera).collect())
        .unwrap_or_default()
}

pub fn points2(value: &Value) -> Vec<pb::OptionalPoint2> {
    value
        .as_array()
        .map(|points| {
            points
                .iter()
                .map(|p| pb::OptionalPoint2 {
                    value: p.as_array().map(|uv| pb::Point2 {
                        u: uv[0].as_f64().expect("u"),
                        v: uv[1].as_f64().expect("v"),
                    }),
                })
                .collect()
        })
        .unwrap_or_default()
}

pub fn doubles(value: &Value) -> Vec<pb::OptionalDouble> {
    value
        .as_array()
        .map(|v| {
            v.iter()
                .map(|x| pb::OptionalDouble { value: x.as_f64() })
                .collect()
        })
        .unwrap_or_default()
}

pub fn keypoint_frames(frames: &Value) -> Vec<pb::FrameInput> {
    let frames = frames.as_array().expect("frames");
    frames
        .iter()
        .map(|f| pb::FrameInput {
            views: f["views"]
                .as_array()
                .expect("views")
                .iter()
                .map(|v| pb::ViewInput {
                    camera: v["camera"].as_str().expect("camera").into(),
                    keypoints: points2(&v["keypoints"]),
                    sigma: points2(&v["sigma"]),
                    scores: doubles(&v["scores"]),
                    persons: v["persons"]
                        .as_array()
                        .map(|persons| {
                            persons
                                .iter()
                                .map(|p| pb::PersonInput {
                                    keypoints: points2(&p["keypoints"]),
                                    sigma: points2(&p["sigma"]),
                                    scores: doubles(&p["scores"]),
                                })
                                .collect()
                        })
                        .unwrap_or_default(),
                })
                .collect(),
        })
        .collect()
}

pub fn triangulate_options(o: &Value) -> pb::TriangulateOptions {
    pb::TriangulateOptions {
        method: o["method"].as_str().unwrap_or_default().into(),
        min_views: o["min_views"].as_u64().map(|v| v as u32),
        score_threshold: o["score_threshold"].as_f64(),
        acceleration_sd: o["acceleration_sd"].as_f64(),
        acceleration_sd_auto: (o["acceleration_sd"] == "auto").then_some(true),
        ..Default::default()
    }
}

pub fn poses_options(o: &Value) -> pb::PosesOptions {
    pb::PosesOptions {
        method: o["method"].as_str().unwrap_or_default().into(),
        return_2d: o["return_2d"].as_bool().unwrap_or(false),
        max_persons: o["max_persons"].as_u64().map(|v| v as u32),
        acceleration_sd: o["acceleration_sd"].as_f64(),
        ..Default::default()
    }
}

pub fn triangulate_request(request: &Value) -> pb::TriangulateRequest {
    pb::TriangulateRequest {
        cameras: cameras(request),
        rig: request["rig"].as_str().map(String::from),
        joints: strings(&request["joints"]),
        frames: keypoint_frames(&request["frames"]),
        options: request.get("options").map(triangulate_options),
    }
}

pub fn session_request(request: &Value) -> pb::SessionRequest {
    let options = &request["options"];
    pb::SessionRequest {
        rig: request["rig"].as_str().map(String::from),
        cameras: cameras(request),
        joints: strings(&request["joints"]),
        options: Some(pb::SessionOptions {
            lag: options["lag"].as_u64().map(|v| v as u32),
            history: options["history"].as_u64().map(|v| v as u32),
            score_threshold: None,
            poses: Some(poses_options(options)),
        }),
    }
}

pub fn keypoint_append(
    id: &str,
    first_index: u64,
    frames: &Value,
    flush: bool,
) -> pb::SessionAppend {
    pb::SessionAppend {
        id: id.into(),
        frames: Some(pb::session_append::Frames::Keypoints(
            pb::SessionFramesRequest {
                first_index: Some(first_index),
                frames: keypoint_frames(frames),
                flush,
            },
        )),
    }
}

pub fn example(name: &str) -> Value {
    let path = repo_root().join("docs/examples").join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("JSON")
}

/// A frame of `/v1/poses`-style views, each with its image bytes.
pub fn image_frame(images: &[(String, Vec<u8>)]) -> pb::PoseFrameInput {
    pb::PoseFrameInput {
        views: images
            .iter()
            .map(|(camera, bytes)| pb::PoseViewInput {
                camera: camera.clone(),
                image: Some(bytes.clone().into()),
                part: None,
                bbox: None,
            })
            .collect(),
    }
}

pub async fn channel(server: &Server) -> Channel {
    let address = server
        .grpc
        .clone()
        .expect("the server logs its gRPC address");
    Endpoint::from_shared(address)
        .expect("endpoint")
        // A small window, so that back-pressure shows after a few answers.
        .initial_stream_window_size(64 * 1024)
        .connect()
        .await
        .expect("connect")
}
