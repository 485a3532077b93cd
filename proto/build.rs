//! Generates the pnp.v1 messages and services (tonic-prost-build) and a file descriptor set for
//! server reflection. Needs `protoc` (Debian's protobuf-compiler, installed by scripts/setup.sh).

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let protos = ["pnp/v1/common.proto", "pnp/v1/control.proto", "pnp/v1/actor.proto", "pnp/v1/discriminator.proto"];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    tonic_prost_build::configure()
        // Every `bytes` field becomes `bytes::Bytes`: chunks and blobs are not copied by the codec.
        .bytes(".")
        .file_descriptor_set_path(out_dir.join("pnp_v1_descriptor.bin"))
        .compile_protos(&protos, &["."])?;
    Ok(())
}
