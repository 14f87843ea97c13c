//! Build-script helper for every crate whose binaries or tests load libtorch.
//!
//! torch-sys links libtorch but exposes its directory only to its direct dependents, and
//! `LD_LIBRARY_PATH` from `.cargo/config.toml` does not reach `cargo test`. So each crate with
//! libtorch-using targets calls [`emit`] from its `build.rs`, which adds an rpath to the libtorch
//! that `LIBTORCH` (set by `.cargo/config.toml`, installed by `scripts/setup.sh`) points at.
//!
//! On a CUDA install the binary must also be linked against `libtorch_cuda` explicitly
//! (`--no-as-needed`), or `tch::Cuda::is_available()` reports false (tch-rs issue 980). The
//! CPU-only install ships `libtorch_cuda.so` without the CUDA libraries it needs, and linking it
//! there stops the binary from starting, so the CUDA link is made only when cuDNN is present.

use std::path::{Path, PathBuf};

/// Emits the linker arguments; call it from `build.rs`.
pub fn emit() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let Some(libtorch) = std::env::var_os("LIBTORCH") else {
        println!(
            "cargo:warning=LIBTORCH is not set: run scripts/setup.sh (binaries will not find libtorch)"
        );
        return;
    };
    // Resolve the symlink so the rpath survives a later `ln -sfn` to another install.
    let root = std::fs::canonicalize(&libtorch).unwrap_or_else(|_| PathBuf::from(&libtorch));
    let lib = root.join("lib");
    println!("cargo:rerun-if-changed={}", lib.display());
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    if is_cuda_install(&root) {
        println!("cargo:rustc-link-search=native={}", lib.display());
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}

/// A full CUDA install has the cuDNN wheel next to torch in site-packages.
fn is_cuda_install(torch_root: &Path) -> bool {
    torch_root
        .parent()
        .is_some_and(|site| site.join("nvidia").join("cudnn").is_dir())
}
