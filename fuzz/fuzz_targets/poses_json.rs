//! `/v1/poses` JSON bodies: the wire type, base64 images, image headers and decoding.
#![no_main]

use libfuzzer_sys::fuzz_target;
use upose3d::api::poses::gather_images;
use upose3d::pipeline::{decode_rgb, encoded_dimensions, ImageSource, MAX_IMAGE_PIXELS};
use upose3d::schema::PosesRequest;

fuzz_target!(|data: &[u8]| {
    let Ok(request) = serde_json::from_slice::<PosesRequest>(data) else {
        return;
    };
    let cameras = request.cameras.clone().unwrap_or_default();
    let Ok(input) = gather_images(request, cameras, None) else {
        return;
    };
    for view in input.frames.iter().flatten() {
        if let ImageSource::Encoded(bytes) = &view.source {
            if let Ok((w, h)) = encoded_dimensions(bytes) {
                if u64::from(w) * u64::from(h) <= MAX_IMAGE_PIXELS {
                    let _ = decode_rgb(bytes);
                }
            }
        }
    }
});
