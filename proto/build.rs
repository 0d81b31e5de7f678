//! Compiles proto/clustrace.proto into OUT_DIR with protox (pure Rust, no protoc): the
//! messages, and the gRPC client and server with the `grpc` feature.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/clustrace.proto");
    let fds = protox::compile(["proto/clustrace.proto"], ["proto"])?;
    let grpc = std::env::var_os("CARGO_FEATURE_GRPC").is_some();
    tonic_prost_build::configure()
        .build_server(grpc)
        .build_client(grpc)
        .compile_fds(fds)?;
    Ok(())
}
