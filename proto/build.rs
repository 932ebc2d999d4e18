//! Compiles `proto/tpsp/v1/*.proto` with protox (pure Rust, no system `protoc`) into prost messages and
//! tonic client + server stubs, and writes the encoded `FileDescriptorSet` to `$OUT_DIR/tpsp_descriptor.bin`
//! for gRPC reflection (`tpsp_proto::FILE_DESCRIPTOR_SET`).

use std::path::PathBuf;

use protox::prost::Message as _;

const PROTO_ROOT: &str = "proto";
const PROTO_FILES: &[&str] =
    &["proto/tpsp/v1/coordinator.proto", "proto/tpsp/v1/perturber.proto", "proto/tpsp/v1/relay.proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed={PROTO_ROOT}");
    for file in PROTO_FILES {
        println!("cargo:rerun-if-changed={file}");
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let fds = protox::compile(PROTO_FILES, [PROTO_ROOT])?;
    // prost-build's `compile_fds` does not write `file_descriptor_set_path` itself (it only reads it back when
    // protoc ran), so the descriptor set for reflection is encoded here.
    std::fs::write(out_dir.join("tpsp_descriptor.bin"), fds.encode_to_vec())?;
    // A relayed chunk is `bytes::Bytes`: the actor hands over its (8-byte aligned) buffer without
    // a copy, and the learner reads it where the decoder put it when that is aligned.
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .bytes(".tpsp.v1.TrajectoryChunk")
        .compile_fds(fds)?;
    Ok(())
}
