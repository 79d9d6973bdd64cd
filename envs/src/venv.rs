//! Where the project's Python venv is: Gymnasium's model files (and its Python) live there.

use std::path::PathBuf;

/// The environment variable that picks another venv at run time.
pub const VENV_VARIABLE: &str = "D2Q_VENV";

/// The venv folder and where that choice came from: `$D2Q_VENV` when set, else the venv this
/// binary was built against (`sys.prefix` of `PYO3_PYTHON`, recorded by `build/rpath.rs`;
/// `.cargo/config.toml` points `PYO3_PYTHON` into `.venv/`).
pub fn venv_with_source() -> Option<(PathBuf, &'static str)> {
    match std::env::var_os(VENV_VARIABLE) {
        Some(dir) if !dir.is_empty() => Some((PathBuf::from(dir), "set by D2Q_VENV")),
        _ => option_env!("D2Q_PYTHON_VENV").map(|dir| (PathBuf::from(dir), "the venv d2q was built with; D2Q_VENV overrides it")),
    }
}

/// The venv folder (see [`venv_with_source`]).
pub fn venv_dir() -> Option<PathBuf> {
    venv_with_source().map(|(dir, _)| dir)
}

/// The venv's `site-packages` folder (`lib/python3.X/site-packages`), if it exists.
pub fn site_packages() -> Option<PathBuf> {
    let lib = venv_dir()?.join("lib");
    std::fs::read_dir(&lib).ok()?.filter_map(Result::ok).map(|entry| entry.path().join("site-packages")).find(|path| {
        path.file_name().is_some() && path.parent().and_then(|p| p.file_name()).is_some_and(|n| n.to_string_lossy().starts_with("python")) && path.is_dir()
    })
}

/// The folder of Gymnasium's MuJoCo model files (`gymnasium/envs/mujoco/assets`).
pub fn gymnasium_mujoco_assets() -> Result<PathBuf, String> {
    let site = site_packages().ok_or_else(|| {
        format!(
            "the Python venv was not found ({}); run ./setup/setup.sh or set D2Q_VENV to the venv folder",
            venv_dir().map_or_else(|| "no venv known".to_owned(), |d| d.display().to_string())
        )
    })?;
    let assets = site.join("gymnasium/envs/mujoco/assets");
    if assets.is_dir() {
        Ok(assets)
    } else {
        Err(format!("Gymnasium's MuJoCo assets are missing at {}; run ./setup/setup.sh", assets.display()))
    }
}
