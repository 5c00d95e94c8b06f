//! Image bytes as a view of `/v1/poses` carries them: header, then the decoder with its limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use upose3d::pipeline::{decode_rgb, encoded_dimensions, MAX_IMAGE_PIXELS};

fuzz_target!(|data: &[u8]| {
    if let Ok((w, h)) = encoded_dimensions(data) {
        if u64::from(w) * u64::from(h) <= MAX_IMAGE_PIXELS {
            let _ = decode_rgb(data);
        }
    }
});
