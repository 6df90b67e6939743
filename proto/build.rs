//! Compiles `proto/segdoom/v1/*.proto` with protox (there is no protoc on our
//! machines) and writes both the prost code and the encoded descriptor set.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/segdoom/v1/segdoom.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("segdoom_v1_descriptor.bin"), fds.encode_to_vec())?;
    prost_build::Config::new().bytes(["."]).compile_fds(fds)?;
    Ok(())
}
