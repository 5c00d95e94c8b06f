//! `/v1/triangulate` bodies: JSON → the wire type → validation against inline
//! cameras → the native solvers (dlt, ransac, mle) for small clips.
#![no_main]

use libfuzzer_sys::fuzz_target;
use upose3d::pipeline::{solve_without_compiler, validate};
use upose3d::schema::TriangulateRequest;

/// Larger clips are valid but slow the fuzzer down without reaching new code.
const MAX_KEYPOINTS: usize = 2_000;

fuzz_target!(|data: &[u8]| {
    let Ok(request) = serde_json::from_slice::<TriangulateRequest>(data) else {
        return;
    };
    let Some(cameras) = request.cameras.clone() else {
        return;
    };
    let size = request.frames.len() * cameras.len() * request.joints.len();
    let Ok(clip) = validate(cameras, &request) else {
        return;
    };
    if size <= MAX_KEYPOINTS {
        let _ = solve_without_compiler(&clip, &request.options);
    }
});
