//! Generates the gRPC service and messages of `proto/upose3d.proto` (one schema
//! for HTTP and gRPC): parsed in Rust by `protox` (no `protoc` to install), then
//! `tonic-prost-build` writes the server and client code into `OUT_DIR`.

const PROTO: &str = "proto/upose3d.proto";

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed={PROTO}");
    let descriptors = protox::compile([PROTO], ["proto"])?;
    tonic_prost_build::configure()
        // Image bytes reach the pipeline without a copy.
        .bytes(".upose3d.v1.PoseViewInput.image")
        .compile_fds(descriptors)?;
    Ok(())
}
