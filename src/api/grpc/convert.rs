//! Between the generated protobuf messages and the JSON API's wire types.
//!
//! Requests go through the JSON shape (`serde_json::Value`, exactly what an
//! HTTP client would post) and then the wire types' own `Deserialize`, so a gRPC
//! request passes the same checks and fails with the same `field` paths as the
//! HTTP one. Image bytes of `/v1/poses`-style views do not go through JSON: they
//! become named parts, as in a multipart body. Answers are mapped field by field.

use std::collections::HashMap;

use bytes::Bytes;
use serde::Serialize;
use serde_json::{json, Map, Value};

use super::pb;
use crate::api::error::ApiError;
pub use crate::api::sessions::typed;
use crate::schema::{
    FrameOutput, PersonOutput, PersonsFrameOutput, PersonsResponse, PosesPersonsResponse,
    PosesResponse, SessionFramesResponse, SessionInfo, SessionPersonsFramesResponse,
    TemporalPriorOutput, TrackOutput, TriangulateResponse, UnmatchedOutput, View2dOutput,
};

/// Image parts of a gRPC request by the part name its view was given.
pub type ImageParts = HashMap<String, Bytes>;

/// Prefix of the part names given to gRPC image views (no JSON client names parts so).
const GRPC_PART_PREFIX: &str = "grpc";

// ---- requests: protobuf -> JSON shape ----------------------------------------

/// Inserts `key` when `value` is present.
fn put<T: Serialize>(object: &mut Map<String, Value>, key: &str, value: Option<T>) {
    if let Some(value) = value {
        object.insert(key.to_string(), json!(value));
    }
}

/// A row-major 3×3 as nested rows when it has nine entries (else as given, for
/// the wire type to refuse with its own message).
fn matrix(values: &[f64]) -> Value {
    if values.len() == 9 {
        json!([&values[0..3], &values[3..6], &values[6..9]])
    } else {
        json!(values)
    }
}

fn camera(camera: &pb::Camera) -> Value {
    let mut object = Map::new();
    object.insert("name".into(), json!(camera.name));
    object.insert("width".into(), json!(camera.width));
    object.insert("height".into(), json!(camera.height));
    object.insert("K".into(), matrix(&camera.k));
    if let Some(distortion) = &camera.distortion {
        object.insert(
            "distortion".into(),
            json!({"model": distortion.model, "coefficients": distortion.coefficients}),
        );
    }
    if !camera.r.is_empty() {
        object.insert("R".into(), matrix(&camera.r));
    }
    if !camera.rvec.is_empty() {
        object.insert("rvec".into(), json!(camera.rvec));
    }
    object.insert("t".into(), json!(camera.t));
    put(&mut object, "units", camera.units.as_ref());
    Value::Object(object)
}

/// `cameras` when the request lists any (proto3 cannot tell absent from empty).
fn cameras(object: &mut Map<String, Value>, list: &[pb::Camera]) {
    if !list.is_empty() {
        object.insert(
            "cameras".into(),
            Value::Array(list.iter().map(camera).collect()),
        );
    }
}

fn points2(points: &[pb::OptionalPoint2]) -> Value {
    Value::Array(
        points
            .iter()
            .map(|p| p.value.as_ref().map_or(Value::Null, |p| json!([p.u, p.v])))
            .collect(),
    )
}

fn doubles(values: &[pb::OptionalDouble]) -> Value {
    Value::Array(values.iter().map(|v| json!(v.value)).collect())
}

/// `keypoints`, `sigma` and `scores` of a view or a person, each when given.
fn keypoint_lists(
    object: &mut Map<String, Value>,
    keypoints: &[pb::OptionalPoint2],
    sigma: &[pb::OptionalPoint2],
    scores: &[pb::OptionalDouble],
) {
    if !keypoints.is_empty() {
        object.insert("keypoints".into(), points2(keypoints));
    }
    if !sigma.is_empty() {
        object.insert("sigma".into(), points2(sigma));
    }
    if !scores.is_empty() {
        object.insert("scores".into(), doubles(scores));
    }
}

fn view(view: &pb::ViewInput) -> Value {
    let mut object = Map::new();
    object.insert("camera".into(), json!(view.camera));
    keypoint_lists(&mut object, &view.keypoints, &view.sigma, &view.scores);
    if !view.persons.is_empty() {
        let persons = view.persons.iter().map(|person| {
            let mut object = Map::new();
            keypoint_lists(
                &mut object,
                &person.keypoints,
                &person.sigma,
                &person.scores,
            );
            Value::Object(object)
        });
        object.insert("persons".into(), Value::Array(persons.collect()));
    }
    Value::Object(object)
}

fn keypoint_frames(frames: &[pb::FrameInput]) -> Value {
    Value::Array(
        frames
            .iter()
            .map(|f| json!({"views": f.views.iter().map(view).collect::<Vec<_>>()}))
            .collect(),
    )
}

/// A number, or `"auto"` when the `_auto` flag of the option is set (not both).
fn number_or_auto(
    object: &mut Map<String, Value>,
    key: &str,
    number: Option<f64>,
    auto: Option<bool>,
) -> Result<(), ApiError> {
    match (number, auto == Some(true)) {
        (Some(_), true) => Err(ApiError::invalid(
            format!("options.{key}"),
            format!("give `{key}` or `{key}_auto`, not both"),
        )),
        (Some(number), false) => {
            object.insert(key.into(), json!(number));
            Ok(())
        }
        (None, true) => {
            object.insert(key.into(), json!("auto"));
            Ok(())
        }
        (None, false) => Ok(()),
    }
}

/// `bone_lengths`: `"fit"`, or the given lengths (not both).
fn bone_lengths(
    object: &mut Map<String, Value>,
    fit: Option<bool>,
    given: &HashMap<String, f64>,
) -> Result<(), ApiError> {
    match (fit == Some(true), given.is_empty()) {
        (true, false) => Err(ApiError::invalid(
            "options.bone_lengths",
            "give `bone_lengths_fit` or `bone_lengths`, not both",
        )),
        (true, true) => {
            object.insert("bone_lengths".into(), json!("fit"));
            Ok(())
        }
        (false, false) => {
            object.insert("bone_lengths".into(), json!(given));
            Ok(())
        }
        (false, true) => Ok(()),
    }
}

/// The options every solve shares, written from a `TriangulateOptions` or a
/// `PosesOptions` message (the same field names in both).
macro_rules! write_solve_options {
    ($object:expr, $options:expr) => {{
        let (object, options) = ($object, $options);
        if !options.method.is_empty() {
            object.insert("method".into(), json!(options.method));
        }
        put(object, "min_views", options.min_views);
        put(object, "ransac_threshold_px", options.ransac_threshold_px);
        put(object, "max_sigma_3d", options.max_sigma_3d);
        put(object, "density", options.density.as_ref());
        put(object, "solver", options.solver.as_ref());
        let auto = options.acceleration_sd_auto;
        number_or_auto(object, "acceleration_sd", options.acceleration_sd, auto)?;
        put(
            object,
            "acceleration_sd_per_s2",
            options.acceleration_sd_per_s2,
        );
        put(object, "frame_rate", options.frame_rate);
        number_or_auto(
            object,
            "sigma_scale",
            options.sigma_scale,
            options.sigma_scale_auto,
        )?;
        bone_lengths(object, options.bone_lengths_fit, &options.bone_lengths)?;
        put(object, "placement_sd", options.placement_sd);
    }};
}

fn triangulate_options(options: &pb::TriangulateOptions) -> Result<Value, ApiError> {
    let mut object = Map::new();
    write_solve_options!(&mut object, options);
    put(&mut object, "score_threshold", options.score_threshold);
    Ok(Value::Object(object))
}

fn poses_options(
    object: &mut Map<String, Value>,
    options: &pb::PosesOptions,
) -> Result<(), ApiError> {
    write_solve_options!(&mut *object, options);
    put(
        object,
        "keypoint_score_threshold",
        options.keypoint_score_threshold,
    );
    put(object, "pose_score_threshold", options.pose_score_threshold);
    put(object, "window", options.window);
    put(object, "estimator", options.estimator.as_ref());
    if options.return_2d {
        object.insert("return_2d".into(), json!(true));
    }
    put(object, "max_persons", options.max_persons);
    Ok(())
}

/// `/v1/poses`-style frames: each view's image becomes a part (moved, not copied).
fn image_frames(
    frames: Vec<pb::PoseFrameInput>,
    parts: &mut ImageParts,
) -> Result<Value, ApiError> {
    let mut out = Vec::with_capacity(frames.len());
    for (f, frame) in frames.into_iter().enumerate() {
        let mut views = Vec::with_capacity(frame.views.len());
        for (v, view) in frame.views.into_iter().enumerate() {
            let path = format!("frames[{f}].views[{v}]");
            if view.part.is_some() {
                return Err(ApiError::invalid(
                    format!("{path}.part"),
                    "gRPC views carry their image in `image`; `part` is for multipart bodies",
                ));
            }
            let image = view.image.ok_or_else(|| {
                ApiError::invalid(
                    format!("{path}.image"),
                    "each view needs its `image` (JPEG or PNG bytes)",
                )
            })?;
            let name = format!("{GRPC_PART_PREFIX}:{f}:{v}");
            parts.insert(name.clone(), image);
            let mut object = Map::new();
            object.insert("camera".into(), json!(view.camera));
            object.insert("part".into(), json!(name));
            put(&mut object, "bbox", view.bbox.map(|b| [b.x, b.y, b.w, b.h]));
            views.push(Value::Object(object));
        }
        out.push(json!({ "views": views }));
    }
    Ok(Value::Array(out))
}

/// A `/v1/triangulate` body.
pub fn triangulate_request(request: &pb::TriangulateRequest) -> Result<Value, ApiError> {
    let mut object = Map::new();
    cameras(&mut object, &request.cameras);
    put(&mut object, "rig", request.rig.as_ref());
    object.insert("joints".into(), json!(request.joints));
    object.insert("frames".into(), keypoint_frames(&request.frames));
    if let Some(options) = &request.options {
        object.insert("options".into(), triangulate_options(options)?);
    }
    Ok(Value::Object(object))
}

/// A `/v1/poses` body and the images its views name.
pub fn poses_request(request: pb::PosesRequest) -> Result<(Value, ImageParts), ApiError> {
    let mut object = Map::new();
    cameras(&mut object, &request.cameras);
    put(&mut object, "rig", request.rig.as_ref());
    if !request.joints.is_empty() {
        object.insert("joints".into(), json!(request.joints));
    }
    if let Some(options) = &request.options {
        let mut options_object = Map::new();
        poses_options(&mut options_object, options)?;
        object.insert("options".into(), Value::Object(options_object));
    }
    let mut parts = ImageParts::new();
    object.insert("frames".into(), image_frames(request.frames, &mut parts)?);
    Ok((Value::Object(object), parts))
}

/// A `POST /v1/sessions` body.
pub fn session_request(request: &pb::SessionRequest) -> Result<Value, ApiError> {
    let mut object = Map::new();
    cameras(&mut object, &request.cameras);
    put(&mut object, "rig", request.rig.as_ref());
    if !request.joints.is_empty() {
        object.insert("joints".into(), json!(request.joints));
    }
    if let Some(options) = &request.options {
        let mut options_object = Map::new();
        if let Some(poses) = &options.poses {
            poses_options(&mut options_object, poses)?;
        }
        put(&mut options_object, "lag", options.lag);
        put(&mut options_object, "history", options.history);
        put(
            &mut options_object,
            "score_threshold",
            options.score_threshold,
        );
        object.insert("options".into(), Value::Object(options_object));
    }
    Ok(Value::Object(object))
}

/// A keypoint append body.
pub fn keypoint_append(request: &pb::SessionFramesRequest) -> Value {
    let mut object = Map::new();
    put(&mut object, "first_index", request.first_index);
    object.insert("frames".into(), keypoint_frames(&request.frames));
    object.insert("flush".into(), json!(request.flush));
    Value::Object(object)
}

/// An image append body and its images.
pub fn image_append(
    request: pb::SessionImageFramesRequest,
) -> Result<(Value, ImageParts), ApiError> {
    let mut object = Map::new();
    put(&mut object, "first_index", request.first_index);
    object.insert("flush".into(), json!(request.flush));
    let mut parts = ImageParts::new();
    object.insert("frames".into(), image_frames(request.frames, &mut parts)?);
    Ok((Value::Object(object), parts))
}

// ---- answers: wire types -> protobuf -------------------------------------------

/// The JSON word of a unit enum (`"mle"`, `"no_match"`, ...).
fn word<T: Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(Value::String(word)) => word,
        _ => String::new(),
    }
}

/// A count on the wire (u32; counts past it are clamped, never wrapped).
fn count(value: usize) -> u32 {
    u32::try_from(value).unwrap_or(u32::MAX)
}

fn optional_doubles(values: &[Option<f64>]) -> Vec<pb::OptionalDouble> {
    values
        .iter()
        .map(|&value| pb::OptionalDouble { value })
        .collect()
}

fn optional_points2(points: &[Option<[f64; 2]>]) -> Vec<pb::OptionalPoint2> {
    points
        .iter()
        .map(|p| pb::OptionalPoint2 {
            value: p.map(|[u, v]| pb::Point2 { u, v }),
        })
        .collect()
}

fn names(lists: &[Vec<String>]) -> Vec<pb::CameraNames> {
    lists
        .iter()
        .map(|names| pb::CameraNames {
            names: names.clone(),
        })
        .collect()
}

fn timing(timing_ms: std::collections::BTreeMap<String, f64>) -> HashMap<String, f64> {
    timing_ms.into_iter().collect()
}

fn temporal_prior(prior: TemporalPriorOutput) -> pb::TemporalPrior {
    pb::TemporalPrior {
        noise_scale: prior.noise_scale,
        acceleration_sd: optional_doubles(&prior.acceleration_sd),
    }
}

pub fn frame(frame: FrameOutput) -> pb::FrameOutput {
    pb::FrameOutput {
        keypoints3d: frame
            .keypoints3d
            .iter()
            .map(|p| pb::OptionalPoint3 {
                value: p.map(|[x, y, z]| pb::Point3 { x, y, z }),
            })
            .collect(),
        covariance: frame
            .covariance
            .iter()
            .map(|c| pb::OptionalCovariance {
                value: c.map(|[cxx, cxy, cxz, cyy, cyz, czz]| pb::Covariance {
                    cxx,
                    cxy,
                    cxz,
                    cyy,
                    cyz,
                    czz,
                }),
            })
            .collect(),
        reprojection_error_px: optional_doubles(&frame.reprojection_error_px),
        views_used: names(&frame.views_used),
        views_discounted: names(&frame.views_discounted),
    }
}

fn person(person: PersonOutput) -> pb::PersonOutput {
    let pose = frame(person.pose);
    pb::PersonOutput {
        id: person.id,
        keypoints3d: pose.keypoints3d,
        covariance: pose.covariance,
        reprojection_error_px: pose.reprojection_error_px,
        views_used: pose.views_used,
        views_discounted: pose.views_discounted,
        views_2d: person
            .views_2d
            .into_iter()
            .map(|(camera, index)| (camera, count(index)))
            .collect(),
    }
}

fn unmatched(unmatched: UnmatchedOutput) -> pb::UnmatchedOutput {
    pb::UnmatchedOutput {
        camera: unmatched.camera,
        person: count(unmatched.person),
        reason: word(&unmatched.reason),
        duplicate_of: unmatched.duplicate_of.map(count),
    }
}

pub fn persons_frame(frame: PersonsFrameOutput) -> pb::PersonsFrameOutput {
    pb::PersonsFrameOutput {
        persons: frame.persons.into_iter().map(person).collect(),
        unmatched: frame.unmatched.into_iter().map(unmatched).collect(),
    }
}

fn track(track: TrackOutput) -> pb::TrackOutput {
    pb::TrackOutput {
        id: track.id,
        first_frame: count(track.first_frame),
        last_frame: count(track.last_frame),
        frames: count(track.frames),
        temporal_prior: track.temporal_prior.map(temporal_prior),
        sigma_scale: track.sigma_scale.unwrap_or_default(),
        placement_sd: track.placement_sd,
    }
}

fn box_of(bbox: [f64; 4]) -> pb::Box {
    let [x, y, w, h] = bbox;
    pb::Box { x, y, w, h }
}

fn view_2d(view: View2dOutput) -> pb::View2dOutput {
    pb::View2dOutput {
        camera: view.camera,
        keypoints: optional_points2(&view.keypoints),
        sigma: optional_points2(&view.sigma),
        scores: optional_doubles(&view.scores),
        compiler_keypoints: view
            .compiler_keypoints
            .as_deref()
            .map(optional_points2)
            .unwrap_or_default(),
        compiler_sigma: view
            .compiler_sigma
            .as_deref()
            .map(optional_points2)
            .unwrap_or_default(),
        bbox: view.bbox.map(box_of),
        score: view.score,
        crop: view.crop,
        person: view.person.map(count),
    }
}

fn views_2d(frames: Option<Vec<Vec<View2dOutput>>>) -> Vec<pb::Views2d> {
    frames
        .unwrap_or_default()
        .into_iter()
        .map(|views| pb::Views2d {
            views: views.into_iter().map(view_2d).collect(),
        })
        .collect()
}

pub fn triangulate_response(response: TriangulateResponse) -> pb::TriangulateResponse {
    pb::TriangulateResponse {
        joints: response.joints,
        units: response.units,
        method: word(&response.method),
        frames: response.frames.into_iter().map(frame).collect(),
        warnings: response.warnings,
        timing_ms: timing(response.timing_ms),
        temporal_prior: response.temporal_prior.map(temporal_prior),
        sigma_scale: response.sigma_scale.unwrap_or_default(),
        placement_sd: response.placement_sd,
    }
}

pub fn persons_response(response: PersonsResponse) -> pb::PersonsResponse {
    pb::PersonsResponse {
        joints: response.joints,
        units: response.units,
        method: word(&response.method),
        frames: response.frames.into_iter().map(persons_frame).collect(),
        tracks: response.tracks.into_iter().map(track).collect(),
        warnings: response.warnings,
        timing_ms: timing(response.timing_ms),
    }
}

pub fn poses_response(response: PosesResponse) -> pb::PosesResponse {
    pb::PosesResponse {
        joints: response.joints,
        units: response.units,
        method: word(&response.method),
        frames: response.frames.into_iter().map(frame).collect(),
        views_2d: views_2d(response.views_2d),
        warnings: response.warnings,
        timing_ms: timing(response.timing_ms),
        temporal_prior: response.temporal_prior.map(temporal_prior),
        sigma_scale: response.sigma_scale.unwrap_or_default(),
        placement_sd: response.placement_sd,
    }
}

pub fn poses_persons_response(response: PosesPersonsResponse) -> pb::PosesPersonsResponse {
    pb::PosesPersonsResponse {
        joints: response.joints,
        units: response.units,
        method: word(&response.method),
        frames: response.frames.into_iter().map(persons_frame).collect(),
        tracks: response.tracks.into_iter().map(track).collect(),
        views_2d: views_2d(response.views_2d),
        warnings: response.warnings,
        timing_ms: timing(response.timing_ms),
    }
}

pub fn session_info(info: SessionInfo) -> pb::SessionInfo {
    pb::SessionInfo {
        id: info.id,
        expires_in_s: info.expires_in_s,
        method: word(&info.method),
        lag: count(info.lag),
        history: count(info.history),
        next_index: info.next_index,
        pending: count(info.pending),
        buffered: count(info.buffered),
        max_buffered: count(info.max_buffered),
        input: info.input,
    }
}

pub fn session_frames_response(response: SessionFramesResponse) -> pb::SessionFramesResponse {
    pb::SessionFramesResponse {
        id: response.id,
        joints: response.joints,
        units: response.units,
        method: word(&response.method),
        frames: response
            .frames
            .into_iter()
            .map(|f| pb::SessionFrameOutput {
                index: f.index,
                frame: Some(frame(f.frame)),
            })
            .collect(),
        next_index: response.next_index,
        pending: count(response.pending),
        temporal_prior: response.temporal_prior.map(temporal_prior),
        placement_sd: response.placement_sd,
        warnings: response.warnings,
        timing_ms: timing(response.timing_ms),
    }
}

pub fn session_persons_response(
    response: SessionPersonsFramesResponse,
) -> pb::SessionPersonsFramesResponse {
    pb::SessionPersonsFramesResponse {
        id: response.id,
        joints: response.joints,
        units: response.units,
        method: word(&response.method),
        frames: response
            .frames
            .into_iter()
            .map(|f| pb::SessionPersonsFrameOutput {
                index: f.index,
                frame: Some(persons_frame(f.frame)),
            })
            .collect(),
        next_index: response.next_index,
        pending: count(response.pending),
        warnings: response.warnings,
        timing_ms: timing(response.timing_ms),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::{NumberOrAuto, PosesRequest, TriangulateRequest};

    fn ring_camera(name: &str) -> pb::Camera {
        pb::Camera {
            name: name.into(),
            width: 640,
            height: 480,
            k: vec![500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
            distortion: None,
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            rvec: Vec::new(),
            t: vec![0.0, 0.0, 3.0],
            units: Some("m".into()),
        }
    }

    #[test]
    fn a_triangulate_message_becomes_the_json_request_with_its_words() {
        let request = pb::TriangulateRequest {
            cameras: vec![ring_camera("a"), ring_camera("b")],
            rig: None,
            joints: vec!["nose".into()],
            frames: vec![pb::FrameInput {
                views: vec![pb::ViewInput {
                    camera: "a".into(),
                    keypoints: vec![pb::OptionalPoint2 {
                        value: Some(pb::Point2 { u: 1.0, v: 2.0 }),
                    }],
                    ..Default::default()
                }],
            }],
            options: Some(pb::TriangulateOptions {
                method: "mle".into(),
                acceleration_sd_auto: Some(true),
                sigma_scale: Some(1.5),
                ..Default::default()
            }),
        };
        let typed: TriangulateRequest =
            super::typed(triangulate_request(&request).expect("converts")).expect("valid");
        let cameras = typed.cameras.expect("cameras");
        assert_eq!(cameras[1].intrinsics[1], [0.0, 500.0, 240.0]);
        assert_eq!(cameras[0].translation, [0.0, 0.0, 3.0]);
        assert_eq!(typed.options.acceleration_sd, Some(NumberOrAuto::Auto));
        assert_eq!(typed.options.sigma_scale, Some(NumberOrAuto::Number(1.5)));
        let view = &typed.frames[0].views[0];
        assert_eq!(view.keypoints.as_deref(), Some(&[Some([1.0, 2.0])][..]));
        assert!(view.sigma.is_none() && view.persons.is_none());
    }

    #[test]
    fn contradictory_options_and_image_views_without_images_are_refused_with_their_field() {
        let options = pb::TriangulateOptions {
            acceleration_sd: Some(3.0),
            acceleration_sd_auto: Some(true),
            ..Default::default()
        };
        let error = triangulate_options(&options).expect_err("both");
        assert_eq!(error.field.as_deref(), Some("options.acceleration_sd"));
        let frames = vec![pb::PoseFrameInput {
            views: vec![pb::PoseViewInput {
                camera: "a".into(),
                ..Default::default()
            }],
        }];
        let error = image_frames(frames, &mut ImageParts::new()).expect_err("no image");
        assert_eq!(error.field.as_deref(), Some("frames[0].views[0].image"));
    }

    #[test]
    fn image_views_name_parts_that_hold_their_bytes() {
        let request = pb::PosesRequest {
            rig: Some("s00".into()),
            frames: vec![pb::PoseFrameInput {
                views: ["a", "a"]
                    .iter()
                    .enumerate()
                    .map(|(i, camera)| pb::PoseViewInput {
                        camera: (*camera).into(),
                        image: Some(Bytes::from(vec![i as u8; 3])),
                        bbox: Some(pb::Box {
                            x: 1.0,
                            y: 2.0,
                            w: 3.0,
                            h: 4.0,
                        }),
                        ..Default::default()
                    })
                    .collect(),
            }],
            ..Default::default()
        };
        let (body, parts) = poses_request(request).expect("converts");
        let typed: PosesRequest = super::typed(body).expect("valid");
        let views = &typed.frames[0].views;
        assert_eq!(views[0].bbox, Some([1.0, 2.0, 3.0, 4.0]));
        // Two views, two parts (by position, whatever their cameras).
        let names: Vec<&String> = views.iter().filter_map(|v| v.part.as_ref()).collect();
        assert_eq!(names.len(), 2);
        assert_ne!(names[0], names[1]);
        assert_eq!(parts[names[1]].as_ref(), &[1, 1, 1]);
    }
}
