//! With a LibTorch backend (`tch` / `cuda` features) the binary loads libtorch at start-up.
//! torch-sys links it but records no run-time path, so the binary would only start with
//! `LD_LIBRARY_PATH` set. torch-sys tells its direct dependents (we are one, for this) which
//! directory it linked against; that directory becomes the binary's rpath.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Some(dir) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", std::path::Path::new(&dir).display());
    }
}
