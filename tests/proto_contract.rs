//! The documented wire format is the implemented one: every JSON example in the
//! README and in `docs/examples/` (the DESIGN.md examples written out as valid
//! JSON) decodes into the Rust wire types, and `proto/upose3d.proto` names every
//! field those types put on the wire.

use std::collections::BTreeSet;
use std::path::PathBuf;

use serde_json::Value;
use upose3d::api::error::ErrorBody;
use upose3d::schema::{
    PersonsResponse, PosesRequest, PosesResponse, SessionFramesRequest, SessionFramesResponse,
    SessionInfo, SessionRequest, TriangulateRequest, TriangulateResponse,
};

fn repo_file(path: &str) -> String {
    let full = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(path);
    std::fs::read_to_string(&full).unwrap_or_else(|e| panic!("{}: {e}", full.display()))
}

/// The fenced ```json blocks of a Markdown file.
fn json_blocks(markdown: &str) -> Vec<String> {
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in markdown.lines() {
        match (&mut current, line.trim_start()) {
            (None, l) if l.starts_with("```json") => current = Some(String::new()),
            (Some(block), l) if l.starts_with("```") => {
                blocks.push(std::mem::take(block));
                current = None;
            }
            (Some(block), _) => {
                block.push_str(line);
                block.push('\n');
            }
            _ => {}
        }
    }
    blocks
}

/// Decodes a document into whichever wire type its top-level keys say it is.
/// A `/v1/poses` request: its views carry an `image` or name a `part`.
fn is_poses_request(value: &Value) -> bool {
    upose3d::api::sessions::has_images(value)
}

fn decode_wire(text: &str, origin: &str) -> Value {
    let value: Value =
        serde_json::from_str(text).unwrap_or_else(|e| panic!("{origin}: not JSON: {e}"));
    if value.get("error").is_some() {
        serde_json::from_value::<ErrorBody>(value.clone())
            .unwrap_or_else(|e| panic!("{origin}: ErrorBody: {e}"));
    } else if is_poses_request(&value) {
        let request: PosesRequest = serde_json::from_value(value.clone())
            .unwrap_or_else(|e| panic!("{origin}: PosesRequest: {e}"));
        assert!(!request.frames.is_empty(), "{origin}");
    } else if value.get("cameras").is_some() || value.get("rig").is_some() {
        let request: TriangulateRequest = serde_json::from_value(value.clone())
            .unwrap_or_else(|e| panic!("{origin}: TriangulateRequest: {e}"));
        assert!(!request.frames.is_empty(), "{origin}");
    } else if value.get("tracks").is_some() {
        serde_json::from_value::<PersonsResponse>(value.clone())
            .unwrap_or_else(|e| panic!("{origin}: PersonsResponse: {e}"));
    } else if value.get("views_2d").is_some() {
        serde_json::from_value::<PosesResponse>(value.clone())
            .unwrap_or_else(|e| panic!("{origin}: PosesResponse: {e}"));
    } else {
        serde_json::from_value::<TriangulateResponse>(value.clone())
            .unwrap_or_else(|e| panic!("{origin}: TriangulateResponse: {e}"));
    }
    value
}

#[test]
fn readme_json_examples_decode_into_the_wire_types() {
    let blocks = json_blocks(&repo_file("README.md"));
    assert!(!blocks.is_empty(), "the README has JSON examples");
    for (i, block) in blocks.iter().enumerate() {
        decode_wire(block, &format!("README.md block {i}"));
    }
}

#[test]
fn design_examples_decode_into_the_wire_types() {
    for file in [
        "triangulate-request.json",
        "triangulate-response.json",
        "poses-request.json",
        "poses-response.json",
        "triangulate-persons-request.json",
        "triangulate-persons-response.json",
        "error.json",
    ] {
        decode_wire(&repo_file(&format!("docs/examples/{file}")), file);
    }
}

fn keys(value: &Value, out: &mut BTreeSet<String>) {
    match value {
        Value::Object(map) => {
            for (k, v) in map {
                out.insert(k.clone());
                keys(v, out);
            }
        }
        Value::Array(items) => items.iter().for_each(|v| keys(v, out)),
        _ => {}
    }
}

/// Field names declared in the proto file.
fn proto_fields() -> BTreeSet<String> {
    repo_file("proto/upose3d.proto")
        .lines()
        .filter_map(|line| {
            let line = line.split("//").next()?.trim();
            let (decl, _) = line.split_once('=')?;
            decl.split_whitespace().last().map(str::to_string)
        })
        .collect()
}

#[test]
fn proto_names_every_wire_field() {
    let fields = proto_fields();
    let mut used = BTreeSet::new();
    for file in [
        "triangulate-request.json",
        "triangulate-response.json",
        "poses-request.json",
        "poses-response.json",
        "triangulate-persons-request.json",
        "triangulate-persons-response.json",
        "error.json",
    ] {
        keys(
            &decode_wire(&repo_file(&format!("docs/examples/{file}")), file),
            &mut used,
        );
    }
    // Maps (timing_ms, views_2d) carry free keys, not fields.
    let cameras = ["cam00", "cam01", "cam02", "cam03"];
    let stages = [
        "total",
        "dlt",
        "mle",
        "compiler",
        "decode",
        "estimator2d",
        "association",
        "rig_health",
    ];
    for free in stages.iter().chain(&cameras) {
        used.remove(*free);
    }
    let missing: Vec<_> = used.difference(&fields).collect();
    assert!(
        missing.is_empty(),
        "fields on the wire but not in proto/upose3d.proto: {missing:?}"
    );
}

/// The session examples (`docs/examples/session-*.json`, written from a real
/// server) decode into their types, and the proto names every field they use.
#[test]
fn session_examples_decode_and_the_proto_names_their_fields() {
    fn decoded<T: serde::de::DeserializeOwned>(file: &str, used: &mut BTreeSet<String>) {
        let text = repo_file(&format!("docs/examples/{file}"));
        let value: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{file}: {e}"));
        serde_json::from_value::<T>(value.clone()).unwrap_or_else(|e| panic!("{file}: {e}"));
        keys(&value, used);
    }
    let mut used = BTreeSet::new();
    decoded::<SessionRequest>("session-request.json", &mut used);
    decoded::<SessionInfo>("session-info.json", &mut used);
    decoded::<SessionFramesRequest>("session-frames-request.json", &mut used);
    decoded::<SessionFramesResponse>("session-frames-response.json", &mut used);
    for free in ["total", "mle", "rig_health"] {
        used.remove(free);
    }
    let fields = proto_fields();
    let missing: Vec<_> = used.difference(&fields).collect();
    assert!(
        missing.is_empty(),
        "session fields not in proto/upose3d.proto: {missing:?}"
    );
}
