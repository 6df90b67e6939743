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
    // Foxglove's image schemas, one descriptor set each (with
    // google/protobuf/timestamp.proto), as MCAP channels of images need.
    let mut foxglove = Vec::new();
    for (name, file) in
        [("raw_image", "foxglove/RawImage.proto"), ("compressed_image", "foxglove/CompressedImage.proto")]
    {
        println!("cargo:rerun-if-changed=proto/{file}");
        let set = protox::compile([file], ["proto"])?;
        std::fs::write(out.join(format!("foxglove_{name}_descriptor.bin")), set.encode_to_vec())?;
        foxglove.push(set);
    }
    let mut all = foxglove.remove(0);
    for set in foxglove {
        for f in set.file {
            if !all.file.iter().any(|g| g.name == f.name) {
                all.file.push(f);
            }
        }
    }
    prost_build::Config::new().bytes(["."]).compile_well_known_types().compile_fds(all)?;
    Ok(())
}
