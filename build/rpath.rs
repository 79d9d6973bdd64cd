//! Shared build script of every d2q crate that links native libraries: it bakes the venv's
//! libtorch folder (and libmujoco's link folder) into the binaries' rpath, so `d2q` and the test
//! binaries start without LD_LIBRARY_PATH. (torch-sys and mujoco-rs link but set no rpath.)
//! Both variables come from `.cargo/config.toml`, which points them into the venv that
//! `setup/setup.sh` makes.
//!
//! It does the same for the libpython of `PYO3_PYTHON` (the interpreter pyo3 builds against, the
//! venv's python): without an rpath to that interpreter's LIBDIR the loader silently picks the
//! system's libpython3.11 in /usr/lib, whose standard library and prefix are not the venv's. It
//! also records, as compile-time variables for `d2q-envs`, that interpreter's `sys.base_prefix`
//! (`D2Q_PYTHON_HOME`, where its standard library is) and `sys.prefix` (`D2Q_PYTHON_VENV`, whose
//! site-packages the embedded Python uses).

use std::process::Command;

/// Emits the rpaths and the Python variables (the whole script for every crate but d2q-cli).
pub fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    match std::env::var("LIBTORCH") {
        Ok(libtorch) if !libtorch.is_empty() => println!("cargo:rustc-link-arg=-Wl,-rpath,{libtorch}/lib"),
        _ => println!("cargo:warning=LIBTORCH is not set: run ./setup/setup.sh (binaries will need LD_LIBRARY_PATH)"),
    }
    if let Ok(mujoco) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        if !mujoco.is_empty() {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{mujoco}");
        }
    }
    match std::env::var("PYO3_PYTHON") {
        Ok(python) if !python.is_empty() => python_paths(&python),
        _ => println!("cargo:warning=PYO3_PYTHON is not set: run ./setup/setup.sh (gym: envs may load the wrong libpython)"),
    }
}

/// Emits the rpath to `python`'s libpython folder, `D2Q_PYTHON_HOME` and `D2Q_PYTHON_VENV`.
fn python_paths(python: &str) {
    let script = "import sys, sysconfig; print(sysconfig.get_config_var('LIBDIR')); print(sys.base_prefix); print(sys.prefix)";
    let output = match Command::new(python).args(["-c", script]).output() {
        Ok(output) if output.status.success() => output,
        _ => {
            println!("cargo:warning=PYO3_PYTHON={python} does not run: run ./setup/setup.sh");
            return;
        }
    };
    let stdout = String::from_utf8_lossy(&output.stdout);
    let mut lines = stdout.lines();
    if let Some(libdir) = lines.next().filter(|l| !l.is_empty() && *l != "None") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
    }
    for variable in ["D2Q_PYTHON_HOME", "D2Q_PYTHON_VENV"] {
        if let Some(prefix) = lines.next().filter(|l| !l.is_empty()) {
            println!("cargo:rustc-env={variable}={prefix}");
        }
    }
}
