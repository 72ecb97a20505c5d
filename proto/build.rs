//! Compiles `legnav/v1/legnav.proto` with protox (a pure-Rust protobuf compiler), so a fresh
//! machine needs no `protoc`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "legnav/v1/legnav.proto";
    println!("cargo:rerun-if-changed={proto}");
    let descriptors = protox::compile([proto], ["."])?;
    tonic_prost_build::configure().bytes(".legnav.v1").compile_fds(descriptors)?;
    Ok(())
}
