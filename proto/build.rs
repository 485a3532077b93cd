//! Generates the pnp.v1 messages and services (tonic-prost-build) and a file descriptor set for
//! server reflection. `protoc` is the one bundled by `protoc-bin-vendored` (so a build needs
//! nothing installed), unless `PROTOC` names another.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let protos = ["pnp/v1/common.proto", "pnp/v1/control.proto", "pnp/v1/actor.proto", "pnp/v1/discriminator.proto"];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    println!("cargo:rerun-if-env-changed=PROTOC");
    let mut config = tonic_prost_build::Config::new();
    match std::env::var_os("PROTOC") {
        Some(p) => config.protoc_executable(p),
        None => config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?),
    };
    tonic_prost_build::configure()
        // Every `bytes` field becomes `bytes::Bytes`: chunks and blobs are not copied by the codec.
        .bytes(".")
        .file_descriptor_set_path(out_dir.join("pnp_v1_descriptor.bin"))
        .compile_with_config(config, &protos, &["."])?;
    Ok(())
}
