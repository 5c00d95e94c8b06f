//! `/v1/poses` multipart bodies: axum's multipart reader and the server's
//! handling of the `metadata` part and the image parts.
#![no_main]

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Request};
use libfuzzer_sys::fuzz_target;
use upose3d::api::poses::{gather_images, read_multipart};
use upose3d::schema::PosesRequest;

const BOUNDARY: &str = "fuzzboundary";

fuzz_target!(|data: &[u8]| {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let Ok(request) = Request::builder()
            .method("POST")
            .uri("/v1/poses")
            .header("content-type", format!("multipart/form-data; boundary={BOUNDARY}"))
            .body(Body::from(data.to_vec()))
        else {
            return;
        };
        let Ok(form) = Multipart::from_request(request, &()).await else {
            return;
        };
        if let Ok((request, parts)) = read_multipart::<PosesRequest>(form).await {
            let cameras = request.cameras.clone().unwrap_or_default();
            let _ = gather_images(request, cameras, parts);
        }
    });
});
