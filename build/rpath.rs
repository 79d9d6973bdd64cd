//! Shared build script of every d2q crate that links libtorch: it bakes the venv's libtorch folder
//! into the binaries' rpath, so `d2q` and the test binaries start without LD_LIBRARY_PATH.
//! (torch-sys links libtorch but sets no rpath.)

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    match std::env::var("LIBTORCH") {
        Ok(libtorch) if !libtorch.is_empty() => {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{libtorch}/lib");
        }
        _ => println!(
            "cargo:warning=LIBTORCH is not set: run ./setup/setup.sh (binaries will need LD_LIBRARY_PATH)"
        ),
    }
}
