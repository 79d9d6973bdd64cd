//! `ConfigError`, and the functions that parse, check and write back one section of a config
//! (a plugin's options): what every plugin and the run configuration share.

use std::fmt;

use serde::de::DeserializeOwned;
use serde::Serialize;

/// A config value that is wrong, with the dotted path of its key (`agent.batch_size`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    /// Dotted key path; empty for the whole document.
    pub path: String,
    /// What is wrong and, where it helps, what would be right.
    pub message: String,
}

impl ConfigError {
    /// An error about the key at `path`.
    pub fn new(path: impl Into<String>, message: impl Into<String>) -> Self {
        Self { path: path.into(), message: message.into() }
    }

    /// An env builder's error placed in the config: a key error under `env_options`, an error
    /// about the env as a whole (an unknown Gymnasium id, say) on `env`.
    pub fn under_env_options(self) -> Self {
        if self.path.is_empty() {
            Self { path: "env".into(), ..self }
        } else {
            self.under("env_options")
        }
    }

    /// The same error with its path placed under `prefix` (`batch_size` to `agent.batch_size`).
    pub fn under(mut self, prefix: &str) -> Self {
        self.path = if self.path.is_empty() { prefix.to_owned() } else { format!("{prefix}.{}", self.path) };
        self
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "`{}`: {}", self.path, self.message)
        }
    }
}

impl std::error::Error for ConfigError {}

/// Deserialises a table into `T`, reporting the path of the offending key on failure.
///
/// `T` should be `#[serde(deny_unknown_fields, default)]` so that typos are caught and absent
/// keys take their documented defaults. Paths in errors are relative to `table`.
pub fn parse_table<T: DeserializeOwned>(table: &toml::Table) -> Result<T, ConfigError> {
    let value = toml::Value::Table(table.clone());
    serde_path_to_error::deserialize(value).map_err(|err| {
        let path = err.path().to_string();
        let path = if path == "." { String::new() } else { path };
        ConfigError::new(path, friendly_serde_message(&err.inner().to_string()))
    })
}

/// Parses a plugin's options (or any config section) into `T`, as [`parse_table`] does, for
/// types made of `#[serde(flatten)]`ed parts too (the hyperparameters TD3, D2Q and DDPG share).
///
/// serde's `flatten` lets such a type down twice: it takes unknown keys without a word, and an
/// error inside a flattened part loses its key. So a key the parsed value does not write back
/// is reported as unknown (with the keys `T` knows), and an error without a key is placed by
/// parsing the keys one at a time. An absent key takes its value from `T::default()`, flattened
/// parts included (SAC's defaults for the keys it shares with TD3 are SAC's, not TD3's).
pub fn parse_section<T: DeserializeOwned + Serialize + Default>(table: &toml::Table) -> Result<T, ConfigError> {
    parse_over(&T::default(), table)
}

/// Parses `overrides` on top of `defaults` (every key of `defaults` written out, those of
/// `overrides` replacing them) with the checks of [`parse_section`]: for sections whose defaults
/// depend on something else (a MuJoCo task's options depend on the task), so `T` has no `Default`.
pub fn parse_over<T: DeserializeOwned + Serialize>(defaults: &T, overrides: &toml::Table) -> Result<T, ConfigError> {
    let base = to_table(defaults);
    parse_checked(&base, overrides, &base)
}

/// `table` on top of `base`, parsed; a key of `table` that `T` does not write back is unknown,
/// listed beside the keys of `known` and those `T` wrote.
fn parse_checked<T: DeserializeOwned + Serialize>(base: &toml::Table, table: &toml::Table, known: &toml::Table) -> Result<T, ConfigError> {
    let parsed: T =
        parse_table(&layered(base, table)).map_err(|error| if error.path.is_empty() { locate_error::<T>(base, table).unwrap_or(error) } else { error })?;
    let written = to_table(&parsed);
    match table.keys().find(|key| !written.contains_key(*key)) {
        None => Ok(parsed),
        Some(key) => {
            let mut known: Vec<String> = known.keys().chain(written.keys()).map(|k| format!("`{k}`")).collect();
            known.sort();
            known.dedup();
            let expected = match known.len() {
                0 => "there are no fields".to_owned(),
                1 => format!("expected {}", known[0]),
                _ => format!("expected one of {}", known.join(", ")),
            };
            Err(ConfigError::new(key.clone(), format!("unknown field `{key}`, {expected}")))
        }
    }
}

/// `base` with the keys of `top` replacing its own.
fn layered(base: &toml::Table, top: &toml::Table) -> toml::Table {
    let mut merged = base.clone();
    merged.extend(top.iter().map(|(key, value)| (key.clone(), value.clone())));
    merged
}

/// The error of the first key of `table` that `T` cannot parse on its own (over `base`), with
/// that key as its path.
fn locate_error<T: DeserializeOwned>(base: &toml::Table, table: &toml::Table) -> Option<ConfigError> {
    table.iter().find_map(|(key, value)| {
        let alone = layered(base, &toml::Table::from_iter([(key.clone(), value.clone())]));
        parse_table::<T>(&alone).err().map(|error| if error.path.is_empty() { ConfigError { path: key.clone(), ..error } } else { error })
    })
}

/// `Ok` if `ok`, else an error about `key`: a validation step that reads as one line.
pub fn ensure(ok: bool, key: &str, message: impl Into<String>) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::new(key, message))
    }
}

/// Serialises a typed config section back to a table (to write the resolved config).
///
/// # Panics
/// If `T` does not serialise to a TOML table (a programming error in the section's type).
pub fn to_table<T: Serialize>(section: &T) -> toml::Table {
    toml::Table::try_from(section).expect("config sections serialise to TOML tables")
}

/// serde's messages name Rust types (`expected usize`); say what a TOML author would write.
fn friendly_serde_message(message: &str) -> String {
    let message = message.lines().next().unwrap_or(message).trim().to_owned();
    [
        ("expected usize", "expected a non-negative integer"),
        ("expected u64", "expected a non-negative integer"),
        ("expected u32", "expected a non-negative integer"),
        ("expected i64", "expected an integer"),
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected a string", "expected a string (in quotes)"),
    ]
    .iter()
    .fold(message, |m, (from, to)| m.replace(from, to))
}
