//! `d2q new-plugin DIR`: writes a critic plugin crate that builds outside this repository.
//!
//! The crate depends on d2q by path (the checkout this binary was built from, or `--d2q`), and
//! carries what cargo reads only inside d2q's checkout otherwise: a `.cargo/config.toml` that
//! points `LIBTORCH`, `MUJOCO_DYNAMIC_LINK_DIR` and `PYO3_PYTHON` at the checkout's venv (made
//! by its `setup/setup.sh`) and shares the checkout's target folder, so the first build reuses
//! what d2q compiled; d2q's build script for the binary's rpath; d2q's `Cargo.lock`, so the
//! crate resolves the versions d2q is tested with; and its release profile, so the shared
//! compiled crates match. `tests/new_plugin.sh` (run by `./test.sh`) builds one and trains with
//! it.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context};

/// Arguments of `d2q new-plugin`.
#[derive(Debug, clap::Args)]
pub struct NewPluginArgs {
    /// Folder of the new crate (must not exist, or be empty); its name is the crate's, the
    /// binary's and the critic's unless --name says otherwise.
    pub dir: PathBuf,
    /// Name of the crate, its binary and its critic (lowercase letters, digits and `-`) [default:
    /// DIR's last component].
    #[arg(long)]
    pub name: Option<String>,
    /// The d2q checkout to depend on [default: the one this binary was built from].
    #[arg(long, value_name = "CHECKOUT")]
    pub d2q: Option<PathBuf>,
}

/// d2q's shared build script, written into the crate as `build.rs`.
const RPATH_BUILD_SCRIPT: &str = include_str!("../../build/rpath.rs");

/// The checkout this binary was built from.
fn own_checkout() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("cli/ has a parent").to_path_buf()
}

/// Runs `d2q new-plugin`: writes the crate and prints how to build and use it.
pub fn new_plugin(args: &NewPluginArgs) -> anyhow::Result<()> {
    let name = match &args.name {
        Some(name) => name.clone(),
        None => args
            .dir
            .file_name()
            .and_then(|n| n.to_str())
            .map(str::to_owned)
            .with_context(|| format!("{}: give a folder with a name, or --name", args.dir.display()))?,
    };
    check_name(&name)?;
    let checkout = args.d2q.clone().unwrap_or_else(own_checkout);
    let checkout = fs::canonicalize(&checkout).with_context(|| format!("--d2q {}: no such folder; give the path of a d2q checkout", checkout.display()))?;
    ensure!(checkout.join("framework/Cargo.toml").is_file(), "--d2q {}: not a d2q checkout (no framework/Cargo.toml)", checkout.display());
    let env = venv_paths(&checkout)?;
    ensure_empty(&args.dir)?;
    let files = crate_files(&name, &checkout, &env)?;
    for (path, text) in &files {
        let path = args.dir.join(path);
        fs::create_dir_all(path.parent().expect("a file in the crate")).with_context(|| format!("creating {}", path.display()))?;
        fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    let dir = args.dir.display();
    println!("wrote the critic plugin crate {name} into {dir} (depends on the d2q checkout at {})", checkout.display());
    println!("  cd {dir} && cargo build --release          # finds libtorch, MuJoCo and Python through .cargo/config.toml");
    println!("  {}/target/release/{name} list               # `{name}` beside d2q's own critics", checkout.display());
    println!("  {}/target/release/{name} train --algo d2q --env Pendulum-v1 --steps 20000 --set agent.critic={name}", checkout.display());
    Ok(())
}

/// A crate, binary and plugin name: lowercase ASCII letters, digits and `-`, starting with a
/// letter, and not the name of one of d2q's critics.
fn check_name(name: &str) -> anyhow::Result<()> {
    let valid = name.starts_with(|c: char| c.is_ascii_lowercase()) && name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-');
    ensure!(valid, "plugin name `{name}`: use lowercase letters, digits and `-`, starting with a letter (for example my-critic); pass --name");
    let taken = d2q_framework::registry::names::<d2q_framework::CriticPlugin>();
    ensure!(!taken.contains(&name), "plugin name `{name}` is already a critic of d2q's ({}); pass another --name", taken.join(", "));
    Ok(())
}

/// `dir` must not exist, or be an empty folder: nothing there is overwritten.
fn ensure_empty(dir: &Path) -> anyhow::Result<()> {
    match fs::read_dir(dir) {
        Ok(mut entries) => ensure!(entries.next().is_none(), "{}: the folder is not empty; give a new folder (nothing was written)", dir.display()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => bail!("{}: a file is there; give a new folder (nothing was written)", dir.display()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", dir.display())),
    }
    Ok(())
}

/// The checkout's `[env]` entries (`.cargo/config.toml`) as absolute paths, each checked to exist.
fn venv_paths(checkout: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let config_file = checkout.join(".cargo/config.toml");
    let text = fs::read_to_string(&config_file).with_context(|| format!("reading {}", config_file.display()))?;
    let config: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", config_file.display()))?;
    let entries = config.get("env").and_then(|e| e.as_table()).with_context(|| format!("{}: no [env] table", config_file.display()))?;
    let mut paths = Vec::new();
    for (key, entry) in entries {
        let value = entry.get("value").and_then(|v| v.as_str()).or_else(|| entry.as_str());
        let value = value.with_context(|| format!("{}: env.{key} has no value", config_file.display()))?;
        let path = checkout.join(value);
        ensure!(
            path.exists(),
            "{key}: {} does not exist; run {}/setup/setup.sh first (it makes the venv d2q links against)",
            path.display(),
            checkout.display()
        );
        paths.push((key.clone(), path));
    }
    Ok(paths)
}

/// Every file of the crate, by path inside it.
fn crate_files(name: &str, checkout: &Path, env: &[(String, PathBuf)]) -> anyhow::Result<Vec<(PathBuf, String)>> {
    let (root, lib) = (checkout.display().to_string(), name.replace('-', "_"));
    let ty = camel_case(name);
    let workspace = fs::read_to_string(checkout.join("Cargo.toml")).context("reading d2q's Cargo.toml")?;
    let lock = fs::read_to_string(checkout.join("Cargo.lock")).context("reading d2q's Cargo.lock")?;
    let profile = workspace.find("[profile.release]").map(|at| &workspace[at..]).context("d2q's Cargo.toml has no [profile.release]")?;
    let env_lines: String = env.iter().map(|(key, path)| format!("{key} = {}\n", toml::Value::String(path.display().to_string()))).collect();
    let fill = |template: &str| template.replace("{name}", name).replace("{lib}", &lib).replace("{Type}", &ty).replace("{root}", &root);
    Ok(vec![
        (PathBuf::from("Cargo.toml"), fill(CARGO_TOML) + profile),
        (PathBuf::from(".cargo/config.toml"), fill(CARGO_CONFIG).replace("{env}", &env_lines)),
        (PathBuf::from("build.rs"), RPATH_BUILD_SCRIPT.to_owned()),
        (PathBuf::from("Cargo.lock"), lock),
        (PathBuf::from("src/lib.rs"), fill(LIB_RS)),
        (PathBuf::from("src/main.rs"), fill(MAIN_RS)),
        (PathBuf::from("README.md"), fill(README)),
        (PathBuf::from(".gitignore"), "/target\n".to_owned()),
    ])
}

/// `my-critic` as `MyCritic`.
fn camel_case(name: &str) -> String {
    name.split('-').filter(|w| !w.is_empty()).map(|w| w[..1].to_ascii_uppercase() + &w[1..]).collect()
}

const CARGO_TOML: &str = r#"# A d2q critic plugin crate, written by `d2q new-plugin`.
[package]
name = "{name}"
version = "0.1.0"
edition = "2021"
publish = false
# d2q's build script: bakes libtorch's, libmujoco's and libpython's folders into the binary's rpath.
build = "build.rs"

[[bin]]
name = "{name}"
path = "src/main.rs"

[dependencies]
# d2q by path, its checkout at {root}. (Once d2q publishes tags:
# `d2q-framework = { git = "<d2q's repository>", tag = "v0.1.0" }`, the same for d2q-cli.)
d2q-framework = { path = "{root}/framework" }
d2q-cli = { path = "{root}/cli" }
serde = { version = "1", features = ["derive"] }
typetag = "0.2"

# Its own workspace, wherever the folder lives.
[workspace]

# d2q's release profile, so the crates compiled in d2q's target folder are reused as they are.
"#;

const CARGO_CONFIG: &str = r#"# Written by `d2q new-plugin`: cargo reads this file when it runs in this folder or below.
# Where the native libraries d2q links come from: the venv of the d2q checkout at {root},
# made by its setup/setup.sh (torch-sys reads LIBTORCH, mujoco-rs MUJOCO_DYNAMIC_LINK_DIR, pyo3 PYO3_PYTHON).
[env]
{env}
[build]
# d2q's own target folder: the first build compiles only this crate, and the binary lands in
# {root}/target/release/{name}. Remove these lines to build in ./target (all of d2q's
# dependencies are then compiled once more, about ten minutes on two cores).
target-dir = "{root}/target"
"#;

const LIB_RS: &str = r#"//! The `{name}` critic, a d2q plugin: `concat(s, a)` through ReLU hidden layers to one linear
//! output, with dropout on the hidden units in the passes of an update. A config selects it by
//! name (`agent.critic = "{name}"`) or with its options (`agent.critic = { type = "{name}",
//! dropout = 0.01 }`); `{name} list` shows it. Change the network in `forward`; add options
//! as fields of `{Type}Options` (each with a doc comment that gives its default).

use d2q_framework::config::{ensure, ConfigError};
use d2q_framework::critic::{Critic, CriticConfig, CriticOutput, CriticPlugin, CriticSpec, PassContext};
use d2q_framework::layers::{linear, linear_stack, Dense};
use d2q_framework::tch::{nn, Tensor};
use serde::{Deserialize, Serialize};

/// The network: hidden layers at `agent.hidden`'s widths, in `agent.precision`.
#[derive(Debug)]
pub struct {Type} {
    hidden: Vec<Dense>,
    out: Dense,
    dropout: f64,
}

impl {Type} {
    /// Builds the layers under `path`, so the agent saves, optimises and soft-updates them.
    /// (`Dense::with_init` takes other initialisers than PyTorch's `nn.Linear` one.)
    pub fn new(path: &nn::Path, spec: &CriticSpec, dropout: f64) -> Self {
        let hidden = linear_stack(&(path / "hidden"), spec.obs_dim + spec.act_dim, &spec.hidden, spec.precision);
        let last = hidden.last().expect("a critic needs at least one hidden layer").out_features();
        Self { hidden, out: linear(&(path / "out"), last, 1), dropout }
    }
}

impl Critic for {Type} {
    /// Q values `[batch, 1]` and the last hidden layer (what D2Q decorrelates). `pass` says
    /// which pass this is (training, target, actor, evaluation) and gives the agent's generator:
    /// draw from it, never from torch's global one, and runs stay reproducible and resume exactly.
    fn forward(&self, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput {
        let mut x = Tensor::cat(&[obs, action], 1);
        for layer in &self.hidden {
            x = x.apply(layer).relu();
            if self.dropout > 0.0 && pass.kind.in_update() {
                x = &x * pass.rng.dropout_mask(&x.size(), self.dropout, x.device());
            }
        }
        CriticOutput { q: x.apply(&self.out), features: x }
    }
}

/// The plugin's options, what `agent.critic` holds: `{ type = "{name}", dropout = 0.0 }`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct {Type}Options {
    /// Probability that a hidden unit is dropped in a pass of an update. Default 0 (none).
    pub dropout: f64,
}

#[typetag::serde(name = "{name}")]
impl CriticConfig for {Type}Options {
    fn description(&self) -> &'static str {
        "MLP critic with dropout in updates (a d2q new-plugin crate)"
    }

    fn validate(&self) -> Result<(), ConfigError> {
        ensure((0.0..1.0).contains(&self.dropout), "dropout", format!("must be at least 0 and below 1, got {}", self.dropout))
    }

    fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic> {
        Box::new({Type}::new(path, spec, self.dropout))
    }
}

// For `list`, and for errors that name the wrong option.
d2q_framework::inventory::submit! { CriticPlugin::of::<{Type}Options>() }

/// Makes sure this crate's registration is linked into a binary (the linker drops crates that
/// nothing references, their registrations with them).
pub fn link() {}
"#;

const MAIN_RS: &str = r#"//! d2q's command line with the `{name}` critic linked in: `{name} train --set agent.critic={name}`.

fn main() -> std::process::ExitCode {
    {lib}::link();
    d2q_cli::main_with_plugins()
}
"#;

const README: &str = r#"# {name}

A d2q critic plugin, written by `d2q new-plugin`. It depends on the d2q checkout at `{root}`
by path; `.cargo/config.toml` points the build at that checkout's venv (libtorch, libmujoco,
Python) and its target folder.

```sh
cargo build --release
{root}/target/release/{name} list
{root}/target/release/{name} train --algo d2q --env Pendulum-v1 --steps 20000 --set agent.critic={name} --run-dir runs/first
{root}/target/release/{name} train --algo d2q --env Hopper-v5 --set 'agent.critic={type="{name}",dropout=0.01}'
{root}/target/release/{name} eval runs/first
```

A run made with this binary needs it again for `eval` and `--resume` (its `machine.log` names
it). Commit `Cargo.lock`: it started as d2q's own, so the crate builds the versions d2q is
tested with. The critic is in `src/lib.rs`; see d2q's `docs/plugins.md`.
"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked_and_give_the_type_name() {
        assert_eq!(camel_case("my-critic"), "MyCritic");
        assert_eq!(camel_case("droq2"), "Droq2");
        check_name("my-critic").unwrap();
        for bad in ["My-Critic", "2critic", "my_critic", "my critic", ""] {
            let err = check_name(bad).unwrap_err().to_string();
            assert!(err.contains("use lowercase letters, digits and `-`"), "{bad}: {err}");
        }
        crate::link_plugins();
        assert!(check_name("mlp").unwrap_err().to_string().contains("already a critic of d2q's"));
    }

    #[test]
    fn the_crate_names_the_checkout_by_absolute_paths_and_nothing_is_left_to_fill() {
        let checkout = own_checkout();
        let env = vec![("LIBTORCH".to_owned(), PathBuf::from("/opt/venv/torch"))];
        let files = crate_files("my-critic", &checkout, &env).unwrap();
        let file = |name: &str| &files.iter().find(|(p, _)| p == Path::new(name)).unwrap().1;
        assert!(file("Cargo.toml").contains(&format!("d2q-framework = {{ path = \"{}/framework\" }}", checkout.display())));
        assert!(file("Cargo.toml").contains("[profile.release]") && file("Cargo.toml").contains("[workspace]\n"));
        assert!(file(".cargo/config.toml").contains("LIBTORCH = \"/opt/venv/torch\"\n"));
        assert!(file(".cargo/config.toml").contains(&format!("target-dir = \"{}/target\"", checkout.display())));
        assert!(file("src/lib.rs").contains("pub struct MyCriticOptions") && file("src/lib.rs").contains("#[typetag::serde(name = \"my-critic\")]"));
        assert!(file("src/main.rs").contains("my_critic::link();"));
        assert_eq!(file("build.rs"), RPATH_BUILD_SCRIPT);
        for (path, text) in &files {
            for placeholder in ["{name}", "{lib}", "{Type}", "{root}", "{env}"] {
                assert!(!text.contains(placeholder), "{}: {placeholder} left", path.display());
            }
        }
    }

    #[test]
    fn an_occupied_folder_is_refused_and_nothing_is_written() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("notes.txt"), "mine").unwrap();
        let args = NewPluginArgs { dir: dir.path().to_path_buf(), name: Some("my-critic".into()), d2q: None };
        let err = new_plugin(&args).unwrap_err().to_string();
        assert!(err.contains("the folder is not empty"), "{err}");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
        assert_eq!(fs::read_to_string(dir.path().join("notes.txt")).unwrap(), "mine");
        let err = new_plugin(&NewPluginArgs { dir: dir.path().join("x"), name: None, d2q: Some(dir.path().to_path_buf()) }).unwrap_err().to_string();
        assert!(err.contains("not a d2q checkout"), "{err}");
    }
}
