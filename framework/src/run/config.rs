//! The run configuration: a TOML file, command-line overrides, and errors that point at the line.
//!
//! Run-level keys sit at the top of the file; the algorithm's hyperparameters live under
//! `[agent]` and are parsed once into the algorithm's own config ([`crate::api::agent::parse_agent`]);
//! env constructor options live under `[env_options]`.
//!
//! ```toml
//! algo = "td3"
//! env = "Pendulum-v1"
//! steps = 20000
//!
//! [agent]
//! batch_size = 100
//! ```

use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::api::agent::{agent_table, parse_agent, AlgorithmConfig};
pub use crate::api::bounds::{check_bounds, Bound};
pub use crate::api::config_error::{ensure, parse_over, parse_section, parse_table, to_table, ConfigError};
use crate::api::memory::{self, MemoryNeed};
use crate::api::registry;

/// Run-level settings: what to train, on what, for how long, and how to evaluate.
///
/// Defaults follow the D2Q paper's protocol where it has one (evaluation every 5000 steps,
/// deterministic policy) and the TD3 reference code elsewhere.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Algorithm plugin name. Default `"td3"`.
    pub algo: String,
    /// Env plugin name. Default `"Pendulum-v1"`.
    pub env: String,
    /// Environment steps to train for. Default 1,000,000 (the paper).
    pub steps: u64,
    /// Seed of everything random in the run: network init, env resets, noise, replay sampling.
    /// Default 0.
    pub seed: u64,
    /// Steps of uniformly random actions before the policy acts and updates begin.
    /// Default 10,000 (the TD3 paper's value; its code later used 25,000).
    pub start_steps: u64,
    /// Evaluate the deterministic policy every this many steps (and once before training).
    /// Default 5000 (the paper).
    pub eval_every: u64,
    /// Episodes per evaluation. Default 10 (the TD3 reference code).
    pub eval_episodes: u64,
    /// Write averaged update metrics to `metrics.jsonl` every this many steps. Default 1000.
    pub log_every: u64,
    /// Write a checkpoint every this many steps (also at the end, and on Ctrl-C or SIGTERM);
    /// 0 writes one only then. Default 50,000: at most about five minutes of a CPU run lost.
    pub checkpoint_every: u64,
    /// Checkpoints kept while a run trains (the newest); a finished run keeps only its last.
    /// Default 2, so a checkpoint damaged while being written still leaves one to resume from.
    pub keep_checkpoints: usize,
    /// Whether checkpoints hold the replay buffer. Default true: only then is a resumed run
    /// identical to an uninterrupted one. Without it, a resumed run refills the buffer with its
    /// current policy before it updates again (a 1M-transition Hopper buffer is about 110 MB).
    pub checkpoint_buffer: bool,
    /// Threads of one run: its matrix products run on this many MKL threads, libtorch's own ops
    /// on one, and the run computes the same bytes at any value (`nn::run_threads`). Capped at
    /// the machine's cores, with a warning; `config.toml` records the value used. Default 1:
    /// MKL's threads wait for each other at every product, so a run with 2 threads beside other
    /// busy processes (a second run, a build) slows down several times instead of speeding up;
    /// give a lone run on an idle machine its cores (`--set threads=2`: 1.6x on two cores).
    /// `d2q sweep` sets 1, as it fills the cores with runs.
    pub threads: usize,
    /// Where networks and updates run: `"cpu"` (default) or `"cuda"` (the first GPU libtorch sees;
    /// without one, the run says so and falls back to the CPU).
    pub device: DeviceChoice,
    /// Options passed to the env's constructor (for example `g = 9.81` for Pendulum-v1).
    pub env_options: toml::Table,
    /// The algorithm's hyperparameters, parsed by the algorithm plugin.
    pub agent: toml::Table,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            algo: "td3".into(),
            env: "Pendulum-v1".into(),
            steps: 1_000_000,
            seed: 0,
            start_steps: 10_000,
            eval_every: 5000,
            eval_episodes: 10,
            log_every: 1000,
            checkpoint_every: 50_000,
            keep_checkpoints: 2,
            checkpoint_buffer: true,
            threads: 1,
            device: DeviceChoice::Cpu,
            env_options: toml::Table::new(),
            agent: toml::Table::new(),
        }
    }
}

impl RunConfig {
    /// Checks the values serde cannot: ranges and relations between keys.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_bounds(&to_table(self), &Self::BOUNDS)
    }

    /// The ranges of the run's numeric keys (the others take any non-negative integer).
    pub const BOUNDS: [Bound; 6] = [
        Bound::at_least("steps", 1),
        Bound::at_least("eval_every", 1),
        Bound::at_least("eval_episodes", 1),
        Bound::at_least("log_every", 1),
        Bound::at_least("threads", 1),
        Bound::at_least("keep_checkpoints", 1),
    ];

    /// Keys a resumed run may change: how long it trains and how it logs, evaluates,
    /// checkpoints and computes. Every other key shapes what is trained.
    pub const RESUMABLE_KEYS: [&'static str; 9] =
        ["steps", "log_every", "eval_every", "eval_episodes", "checkpoint_every", "keep_checkpoints", "checkpoint_buffer", "threads", "device"];

    /// Checks that this config may continue a run started with `saved`: it differs at most in
    /// [`RunConfig::RESUMABLE_KEYS`]. The error names the first key that differs, with both values.
    pub fn check_resumable_from(&self, saved: &RunConfig) -> Result<(), ConfigError> {
        let strip = |run: &RunConfig| {
            let mut table = to_table(run);
            Self::RESUMABLE_KEYS.iter().for_each(|key| {
                table.remove(*key);
            });
            table
        };
        let (mut mine, mut theirs) = (strip(self), strip(saved));
        // Name the algorithm or env first: a different one also changes `[agent]`.
        let first = ["algo", "env"]
            .iter()
            .find_map(|key| first_difference(&mine.remove(*key)?, &theirs.remove(*key)?, key))
            .or_else(|| first_difference(&toml::Value::Table(mine), &toml::Value::Table(theirs), ""));
        match first {
            None => Ok(()),
            Some((path, here, there)) => Err(ConfigError::new(
                path,
                format!(
                    "is {here} here but {there} in the run being resumed; a resumed run may change only {} (start a new run in another --run-dir to change it)",
                    Self::RESUMABLE_KEYS.join(", ")
                ),
            )),
        }
    }

    /// The config as TOML text, `[agent]` last.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }
}

/// The first dotted path at which `a` and `b` differ, with both values as TOML (`(absent)` for
/// a missing key).
fn first_difference(a: &toml::Value, b: &toml::Value, path: &str) -> Option<(String, String, String)> {
    let join = |key: &str| if path.is_empty() { key.to_owned() } else { format!("{path}.{key}") };
    match (a, b) {
        (toml::Value::Table(a), toml::Value::Table(b)) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|key| match (a.get(key), b.get(key)) {
                (Some(x), Some(y)) => first_difference(x, y, &join(key)),
                (x, y) => {
                    let show = |v: Option<&toml::Value>| v.map_or("(absent)".to_owned(), ToString::to_string);
                    Some((join(key), show(x), show(y)))
                }
            })
        }
        _ if a == b => None,
        _ => Some((path.to_owned(), a.to_string(), b.to_string())),
    }
}

/// The `device` setting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// The CPU.
    #[default]
    Cpu,
    /// The first CUDA GPU.
    Cuda,
}

impl DeviceChoice {
    /// The device asked for, without checking that it exists (what `"auto"` settings are
    /// resolved for: a CUDA run that falls back to the CPU keeps what it planned).
    pub fn planned(self) -> tch::Device {
        match self {
            DeviceChoice::Cpu => tch::Device::Cpu,
            DeviceChoice::Cuda => tch::Device::Cuda(0),
        }
    }

    /// The libtorch device to use, and a warning when a GPU was asked for but none is available
    /// (a CPU-only libtorch, as `setup/setup.sh` installs by default, or no GPU).
    pub fn resolve(self) -> (tch::Device, Option<String>) {
        if self == DeviceChoice::Cpu {
            return (tch::Device::Cpu, None);
        }
        let fallback = |why: String| (tch::Device::Cpu, Some(format!("device = \"cuda\", but {why}: training on the CPU")));
        if let Err(error) = load_libtorch_cuda() {
            return fallback(format!(
                "libtorch's CUDA library does not load ({error}; the default set-up installs CPU-only libtorch, D2Q_TORCH=cuda ./setup/setup.sh installs the CUDA one)"
            ));
        }
        if tch::Cuda::is_available() {
            (tch::Device::Cuda(0), None)
        } else {
            fallback("libtorch sees no CUDA GPU (no NVIDIA driver or device on this machine)".into())
        }
    }
}

/// Loads `libtorch_cuda.so` (from the binaries' rpath: the venv's torch), which registers
/// libtorch's CUDA backend as it loads.
///
/// Why at run time: nothing in d2q calls into that library, so the linker's `--as-needed`
/// default drops it from the binaries even when torch-sys asks for it, and libtorch then sees no
/// GPU. The lean CPU install has the file but not the CUDA libraries it needs, so loading it
/// there fails, with the loader's message.
#[allow(unsafe_code)]
fn load_libtorch_cuda() -> Result<(), String> {
    static LOADED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    LOADED
        .get_or_init(|| {
            // SAFETY: dlopen with a NUL-terminated name; the handle is kept for the process's
            // life (never closed), as libtorch's own CUDA library expects. dlerror's message is
            // read at once, on the thread that called dlopen.
            unsafe {
                if !libc::dlopen(c"libtorch_cuda.so".as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL).is_null() {
                    return Ok(());
                }
                let error = libc::dlerror();
                Err(if error.is_null() { "dlopen failed".into() } else { std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned() })
            }
        })
        .clone()
}

/// A `--set key.path=value` override from the command line.
///
/// The value is read as a TOML value (`256`, `1e-3`, `true`, `[400, 300]`, `"x"`); anything that
/// is not valid TOML is taken as a plain string, so `--set env=Hopper-v5` needs no quotes.
#[derive(Clone, Debug, PartialEq)]
pub struct Override {
    /// Dotted key path.
    pub key: String,
    /// The parsed value.
    pub value: toml::Value,
    /// How the user wrote it, for messages (`--set agent.lr=1e-3`).
    pub origin: String,
}

impl Override {
    /// An override with a known value; `origin` is how it was written on the command line.
    pub fn new(key: &str, value: toml::Value, origin: impl Into<String>) -> Self {
        Self { key: key.to_owned(), value, origin: origin.into() }
    }
}

impl FromStr for Override {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (key, raw) = s.split_once('=').ok_or_else(|| format!("`{s}` is not KEY=VALUE (for example agent.batch_size=256)"))?;
        let key = key.trim();
        if key.is_empty() || key.split('.').any(|part| part.is_empty()) {
            return Err(format!("`{s}`: the key must be a dotted path like agent.batch_size"));
        }
        let raw = raw.trim();
        let value =
            toml::from_str::<toml::Table>(&format!("v = {raw}")).ok().and_then(|mut t| t.remove("v")).unwrap_or_else(|| toml::Value::String(raw.to_owned()));
        Ok(Self::new(key, value, format!("--set {key}={raw}")))
    }
}

/// Sets `key` (dotted) in `table` to `value`, creating intermediate tables.
fn set_path(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().expect("split yields at least one part");
    let mut current = table;
    for (depth, part) in parts.iter().enumerate() {
        let entry = current.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        current = entry.as_table_mut().ok_or_else(|| format!("`{}` is a value, not a table", parts[..=depth].join(".")))?;
    }
    current.insert(last.to_owned(), value);
    Ok(())
}

/// A fully resolved configuration: run-level keys with defaults filled in, and `[agent]`
/// parsed once by the algorithm `algo` names.
#[derive(Clone, Debug)]
pub struct ResolvedConfig {
    /// Every key, defaults included (`agent` is [`ResolvedConfig::agent`] as a table).
    pub run: RunConfig,
    /// The algorithm and its hyperparameters, typed and validated.
    pub agent: Box<dyn AlgorithmConfig>,
    /// About how many bytes the run will hold ([`crate::api::memory`]); checked against what the
    /// machine allows.
    pub memory: u64,
}

/// Where a config came from, to point errors at the right line.
struct Source<'a> {
    file: Option<&'a Path>,
    text: &'a str,
    overrides: &'a [Override],
}

impl Source<'_> {
    /// Turns an error about `path` into a one-line message naming the file and line, or the
    /// command-line override that set the key.
    fn locate(&self, err: ConfigError) -> anyhow::Error {
        if let Some(o) = self.overrides.iter().rev().find(|o| err.path == o.key || err.path.starts_with(&format!("{}.", o.key))) {
            // A message that starts with the value itself (an env builder's "gym:X: ...") would
            // repeat what the origin already says ("--env gym:X").
            let repeated = o.value.as_str().map(|value| format!("{value}: "));
            let message = repeated.and_then(|prefix| err.message.strip_prefix(&prefix)).unwrap_or(&err.message);
            return anyhow::anyhow!("{}: {message}", o.origin);
        }
        match self.file {
            Some(file) => match line_of_key(self.text, &err.path) {
                Some(line) => anyhow::anyhow!("{}:{line}: {err}", file.display()),
                None => anyhow::anyhow!("{}: {err}", file.display()),
            },
            None => anyhow::anyhow!("{err}"),
        }
    }
}

/// 1-based line of the key at a dotted `path` in TOML `text`, or of its nearest existing parent.
fn line_of_key(text: &str, path: &str) -> Option<usize> {
    let doc = toml_edit::Document::parse(text.to_owned()).ok()?;
    let mut table: &dyn toml_edit::TableLike = doc.as_table();
    let mut line = None;
    for part in path.split('.').filter(|p| !p.is_empty()) {
        let Some((key, item)) = table.get_key_value(part) else { break };
        if let Some(span) = key.span() {
            line = Some(text[..span.start].matches('\n').count() + 1);
        }
        match item.as_table_like() {
            Some(inner) => table = inner,
            None => break,
        }
    }
    line
}

/// Reads a config: the file (if any), then the overrides in order, then defaults and validation
/// of the run-level keys and of `[agent]` by the named algorithm.
///
/// Every error is one line naming the file and line of the bad key, or the override that set it.
pub fn load(file: Option<&Path>, overrides: &[Override]) -> anyhow::Result<ResolvedConfig> {
    let text = match file {
        Some(path) => read_config_file(path)?,
        None => String::new(),
    };
    let mut table: toml::Table = toml::from_str(&text).map_err(|err| {
        let file = file.map(|f| f.display().to_string()).unwrap_or_default();
        let at = err.span().map(|span| {
            let before = &text[..span.start];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!(":{line}:{column}")
        });
        anyhow::anyhow!("{file}{}: invalid TOML: {}", at.unwrap_or_default(), err.message().trim())
    })?;
    if let (Some(file), true) = (file, table.contains_key("sweep")) {
        anyhow::bail!("{} is a sweep file (it has a [sweep] table): run it with `d2q sweep {}`", file.display(), file.display());
    }
    for o in overrides {
        set_path(&mut table, &o.key, o.value.clone()).map_err(|e| anyhow::anyhow!("{}: {e}", o.origin))?;
    }
    let source = Source { file, text: &text, overrides };
    let mut run: RunConfig = parse_table(&table).map_err(|e| source.locate(e))?;
    run.validate().map_err(|e| source.locate(e))?;
    let env = registry::find_env(&run.env).map_err(|e| source.locate(ConfigError::new("env", e.to_string())))?;
    // Build the env once so that a bad `[env_options]` key or model file fails here, with its line.
    let built = (env.build)(&run.env, &run.env_options).map_err(|e| source.locate(e.under_env_options()))?;
    let mut agent = parse_agent(&run.algo, &run.agent).map_err(|e| source.locate(e))?;
    agent.resolve_for(run.device.planned());
    run.agent = agent_table(&*agent);
    // Before anything is allocated or written: a run that cannot fit is one line, not an abort.
    let mut needs = agent.memory_needs(built.observation_space().dim(), built.action_space().dim());
    if let (true, Some(buffer)) = (run.checkpoint_buffer, needs.iter_mut().find(|n| n.key == "agent.buffer_size")) {
        *buffer = MemoryNeed { what: "the replay buffer and its copy while a checkpoint is written", bytes: buffer.bytes.saturating_mul(2), key: buffer.key };
    }
    let memory = memory::check(&needs, memory::allowed_bytes()).map_err(|e| source.locate(e))?;
    Ok(ResolvedConfig { run, agent, memory })
}

fn read_config_file(path: &Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).map_err(|err| match err.kind() {
        std::io::ErrorKind::NotFound => anyhow::anyhow!("config file {} not found (configs/ has examples)", path.display()),
        _ => anyhow::anyhow!("cannot read config file {}: {err}", path.display()),
    })
}

/// The default run directory for a config: `runs/<algo>-<env>-seed<seed>`, with `-2`, `-3`, ...
/// appended when that folder already exists, so earlier runs are never overwritten.
pub fn default_run_dir(run: &RunConfig) -> PathBuf {
    let base = format!("{}-{}-seed{}", run.algo, run.env.replace([':', '/'], "_"), run.seed);
    let root = Path::new("runs");
    let mut candidate = root.join(&base);
    let mut n = 2;
    while candidate.exists() {
        candidate = root.join(format!("{base}-{n}"));
        n += 1;
    }
    candidate
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Toy {
        batch_size: usize,
        lr: f64,
    }

    impl Default for Toy {
        fn default() -> Self {
            Self { batch_size: 100, lr: 1e-3 }
        }
    }

    fn table(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn parse_table_fills_defaults_and_names_bad_keys() {
        assert_eq!(parse_table::<Toy>(&table("lr = 0.5")).unwrap(), Toy { batch_size: 100, lr: 0.5 });
        let err = parse_table::<Toy>(&table("batch_sise = 5")).unwrap_err();
        assert_eq!(err.path, "batch_sise");
        assert!(err.message.contains("unknown field `batch_sise`"), "{}", err.message);
        let err = parse_table::<Toy>(&table("batch_size = -5")).unwrap_err();
        assert_eq!(err.path, "batch_size");
        assert!(err.message.contains("expected a non-negative integer"), "{}", err.message);
    }

    #[test]
    fn overrides_parse_toml_values_or_fall_back_to_strings() {
        let o: Override = "agent.batch_size=256".parse().unwrap();
        assert_eq!((o.key.as_str(), o.value), ("agent.batch_size", toml::Value::Integer(256)));
        let o: Override = "agent.hidden=[64, 64]".parse().unwrap();
        assert_eq!(o.value, toml::Value::Array(vec![64.into(), 64.into()]));
        let o: Override = "env=Hopper-v5".parse().unwrap();
        assert_eq!(o.value, toml::Value::String("Hopper-v5".into()));
        assert!("agent.lr".parse::<Override>().is_err());
        assert!("agent..lr=1".parse::<Override>().is_err());
    }

    #[test]
    fn set_path_creates_tables_and_refuses_to_descend_into_values() {
        let mut t = table("steps = 5");
        set_path(&mut t, "agent.lr", 0.1.into()).unwrap();
        assert_eq!(t["agent"]["lr"].as_float(), Some(0.1));
        assert!(set_path(&mut t, "steps.x", 1.into()).unwrap_err().contains("`steps` is a value"));
    }

    #[test]
    fn line_of_key_finds_nested_keys() {
        let text = "algo = \"td3\"\n\n[agent]\nlr = 1\nbatch_sise = 3\n";
        assert_eq!(line_of_key(text, "algo"), Some(1));
        assert_eq!(line_of_key(text, "agent.batch_sise"), Some(5));
        assert_eq!(line_of_key(text, "agent.missing"), Some(3), "falls back to the parent table");
        assert_eq!(line_of_key("[agent]\nx = { a = 1 }\n", "agent.x.a"), Some(2));
    }

    #[test]
    fn run_config_validation() {
        let run = RunConfig { eval_every: 0, ..RunConfig::default() };
        assert_eq!(run.validate().unwrap_err().path, "eval_every");
        assert!(RunConfig::default().validate().is_ok());
    }

    #[test]
    fn resuming_may_change_only_the_resumable_keys() {
        let saved = RunConfig { agent: table("hidden = [400, 300]\nlr = 0.001"), ..RunConfig::default() };
        let longer = RunConfig { steps: 2_000_000, threads: 2, checkpoint_every: 10, ..saved.clone() };
        assert!(longer.check_resumable_from(&saved).is_ok());
        let wider = RunConfig { agent: table("hidden = [256, 256]\nlr = 0.001"), ..saved.clone() };
        let err = wider.check_resumable_from(&saved).unwrap_err();
        assert_eq!(err.path, "agent.hidden");
        assert!(err.message.starts_with("is [256, 256] here but [400, 300] in the run being resumed"), "{}", err.message);
        let other = RunConfig { algo: "d2q".into(), ..saved.clone() };
        assert_eq!(other.check_resumable_from(&saved).unwrap_err().path, "algo");
        let extra = RunConfig { env_options: table("g = 9.0"), ..saved.clone() };
        let err = extra.check_resumable_from(&saved).unwrap_err();
        assert_eq!((err.path.as_str(), err.message.starts_with("is 9.0 here but (absent)")), ("env_options.g", true), "{}", err.message);
    }

    #[test]
    fn resolved_config_round_trips_through_toml() {
        let run = RunConfig { steps: 7, ..RunConfig::default() };
        let back: RunConfig = toml::from_str(&run.to_toml()).unwrap();
        assert_eq!(back, run);
    }
}
