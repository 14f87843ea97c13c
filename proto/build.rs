fn main() -> Result<(), Box<dyn std::error::Error>> {
    // protoc comes from a crate, so no system package is needed.
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY: a build script is single-threaded; nothing else reads the environment concurrently.
    unsafe { std::env::set_var("PROTOC", protoc) };
    println!("cargo:rerun-if-changed=pedreg.proto");
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_protos(&["pedreg.proto"], &["."])?;
    Ok(())
}
