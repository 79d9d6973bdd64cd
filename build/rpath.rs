//! Shared build script of every d2q crate that links native libraries: it bakes the venv's
//! libtorch folder (and libmujoco's link folder) into the binaries' rpath, so `d2q` and the test
//! binaries start without LD_LIBRARY_PATH. (torch-sys and mujoco-rs link but set no rpath.)
//! Both variables come from `.cargo/config.toml`, which points them into the venv that
//! `setup/setup.sh` makes.

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    match std::env::var("LIBTORCH") {
        Ok(libtorch) if !libtorch.is_empty() => println!("cargo:rustc-link-arg=-Wl,-rpath,{libtorch}/lib"),
        _ => println!("cargo:warning=LIBTORCH is not set: run ./setup/setup.sh (binaries will need LD_LIBRARY_PATH)"),
    }
    if let Ok(mujoco) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        if !mujoco.is_empty() {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{mujoco}");
        }
    }
}
