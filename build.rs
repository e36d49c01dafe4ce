//! Compiles `proto/flowdepth/v1/flowdepth.proto` (the API's source of truth) with protox, a
//! pure-Rust protobuf compiler (no protoc needed), into the tonic server and client and the
//! encoded file descriptor set that gRPC reflection serves.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/flowdepth/v1/flowdepth.proto";
    println!("cargo:rerun-if-changed={proto}");
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler.include_source_info(true);
    compiler.open_file(proto)?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("flowdepth_descriptor.bin"), compiler.encode_file_descriptor_set())?;
    tonic_prost_build::configure()
        .bytes(".")
        .build_server(true).build_client(true).compile_fds(compiler.file_descriptor_set())?;
    Ok(())
}
