//! Where the project's Python venv is: Gymnasium's model files (and its Python) live there.

use std::path::PathBuf;

/// The venv folder: `$D2Q_VENV` when set, else the venv this binary was built against (the
/// parent of `bin/python` in `PYO3_PYTHON`, which `.cargo/config.toml` points into `.venv/`).
pub fn venv_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("D2Q_VENV").filter(|d| !d.is_empty()) {
        return Some(PathBuf::from(dir));
    }
    let python = PathBuf::from(option_env!("PYO3_PYTHON")?);
    Some(python.parent()?.parent()?.to_path_buf())
}

/// The venv's `site-packages` folder (`lib/python3.X/site-packages`), if it exists.
pub fn site_packages() -> Option<PathBuf> {
    let lib = venv_dir()?.join("lib");
    std::fs::read_dir(&lib)
        .ok()?
        .filter_map(Result::ok)
        .map(|entry| entry.path().join("site-packages"))
        .find(|path| path.file_name().is_some() && path.parent().and_then(|p| p.file_name()).is_some_and(|n| n.to_string_lossy().starts_with("python")) && path.is_dir())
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
