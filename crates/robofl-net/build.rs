fn main() {
    // A vendored protoc: the build needs nothing beyond the Rust toolchain.
    let protoc = protoc_bin_vendored::protoc_bin_path().expect("vendored protoc for this platform");
    std::env::set_var("PROTOC", protoc);
    tonic_prost_build::configure()
        .compile_protos(&["proto/robofl_federation.proto"], &["proto"])
        .expect("compiling proto/robofl_federation.proto");
}
