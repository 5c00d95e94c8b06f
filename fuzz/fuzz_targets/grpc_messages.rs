//! gRPC messages: protobuf bytes → the generated message (as tonic decodes it)
//! → the HTTP route's JSON body (`api::grpc::convert`) → the wire type, for
//! every request message a client can send; triangulate requests on to
//! validation against their inline cameras.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use upose3d::api::grpc::{convert, pb};
use upose3d::pipeline::validate;
use upose3d::schema::{
    PosesRequest, SessionFramesRequest, SessionImageFramesRequest, SessionRequest,
    TriangulateRequest,
};

fuzz_target!(|data: &[u8]| {
    // The first byte picks the message, as a method path would.
    let Some((&kind, bytes)) = data.split_first() else {
        return;
    };
    match kind % 4 {
        0 => {
            let Ok(message) = pb::TriangulateRequest::decode(bytes) else {
                return;
            };
            let Ok(body) = convert::triangulate_request(&message) else {
                return;
            };
            if let Ok(request) = convert::typed::<TriangulateRequest>(body) {
                if let Some(cameras) = request.cameras.clone() {
                    let _ = validate(cameras, &request);
                }
            }
        }
        1 => {
            if let Ok(message) = pb::PosesRequest::decode(bytes) {
                if let Ok((body, _parts)) = convert::poses_request(message) {
                    let _ = convert::typed::<PosesRequest>(body);
                }
            }
        }
        2 => {
            if let Ok(message) = pb::SessionRequest::decode(bytes) {
                if let Ok(body) = convert::session_request(&message) {
                    let _ = convert::typed::<SessionRequest>(body);
                }
            }
        }
        _ => {
            let Ok(message) = pb::SessionAppend::decode(bytes) else {
                return;
            };
            match message.frames {
                Some(pb::session_append::Frames::Keypoints(frames)) => {
                    let _ = convert::typed::<SessionFramesRequest>(convert::keypoint_append(&frames));
                }
                Some(pb::session_append::Frames::Images(frames)) => {
                    if let Ok((body, _parts)) = convert::image_append(frames) {
                        let _ = convert::typed::<SessionImageFramesRequest>(body);
                    }
                }
                None => {}
            }
        }
    }
});
