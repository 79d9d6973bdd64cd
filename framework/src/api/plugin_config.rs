//! Plugins with options: a plugin kind's config trait (`CriticConfig`, ...) whose implementors
//! typetag deserialises by their `type`, each plugin's [`Registration`], and [`Choice`], the
//! config value that selects a plugin by name or by a table of its `type` and options.
//!
//! A plugin is one struct of its options that implements its kind's config trait under
//! `#[typetag::serde(name = "...")]`, plus a registration (`CriticPlugin::of::<T>()`, submitted
//! with `inventory::submit!`) that `d2q list` reads and that names a wrong option, which
//! typetag's own messages do not (they stop at the table).

use std::fmt;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::api::config_error::{parse_section, ConfigError};
use crate::api::registry::{self, Plugin};

/// What every plugin kind's config trait object offers.
pub trait PluginConfig {
    /// The kind in messages ("critic").
    const KIND: &'static str;
    /// The plugin's registered name (its typetag name).
    fn name(&self) -> &'static str;
    /// One line shown by `d2q list`.
    fn description(&self) -> &'static str;
    /// Checks what serde cannot (ranges, relations); error paths are option names.
    fn validate(&self) -> Result<(), ConfigError>;
}

/// Makes `dyn $config` a plugin kind named `$kind` in messages: implements [`PluginConfig`] for
/// it from the kind trait's own methods and typetag's name, gives its [`Registration`] the
/// constructor `of::<Options>()`, and collects its registrations. A macro because each kind is a
/// different trait object: no function or generic impl can unsize an `Options` into each of them.
macro_rules! plugin_kind {
    ($config:ident, $kind:literal) => {
        impl $crate::api::plugin_config::PluginConfig for dyn $config {
            const KIND: &'static str = $kind;
            fn name(&self) -> &'static str {
                self.typetag_name()
            }
            fn description(&self) -> &'static str {
                $config::description(self)
            }
            fn validate(&self) -> Result<(), $crate::api::config_error::ConfigError> {
                $config::validate(self)
            }
        }

        impl $crate::api::plugin_config::Registration<dyn $config> {
            #[doc = concat!("The registration of the ", $kind, " whose options are `C`.")]
            pub const fn of<C: $config + Default + serde::de::DeserializeOwned + serde::Serialize + 'static>() -> Self {
                Self { defaults: || Box::new(C::default()), parse: |options| $crate::api::plugin_config::parse_options(options, |c: C| Box::new(c)) }
            }
        }

        inventory::collect!($crate::api::plugin_config::Registration<dyn $config>);
    };
}
pub(crate) use plugin_kind;

/// A plugin's parse of its options (a table without `type`); error paths are option names.
pub type ParseOptions<T> = fn(&toml::Table) -> Result<Box<T>, ConfigError>;

/// Registration of a plugin whose options implement `T` (a kind's config trait); each kind has
/// a `of::<Options>()` constructor.
pub struct Registration<T: ?Sized + 'static> {
    /// The plugin's options, every one at its default.
    pub defaults: fn() -> Box<T>,
    /// Parses the plugin's options, naming a wrong one.
    pub parse: ParseOptions<T>,
}

impl<T: ?Sized> fmt::Debug for Registration<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Registration").finish_non_exhaustive()
    }
}

impl<T: ?Sized + PluginConfig> Registration<T>
where
    T: Serialize,
{
    /// The options with their defaults, as `d2q list` shows them (`eps = 1e-5`); empty for a
    /// plugin without options.
    pub fn default_options(&self) -> toml::Table {
        options_without_type(&*(self.defaults)())
    }
}

impl<T: ?Sized + PluginConfig + 'static> Plugin for Registration<T>
where
    Registration<T>: inventory::Collect,
    T: Serialize,
{
    const KIND: &'static str = T::KIND;
    fn name(&self) -> &'static str {
        (self.defaults)().name()
    }
    fn description(&self) -> &'static str {
        (self.defaults)().description()
    }
    fn all() -> Vec<&'static Self> {
        let mut all: Vec<&'static Self> = inventory::iter::<Self>.into_iter().collect();
        all.sort_by_key(|p| p.name());
        all
    }
    fn options(&self) -> Option<toml::Table> {
        Some(self.default_options())
    }
}

/// `T`'s options (a plugin's config struct) parsed from a table, boxed by `boxed`: the body of
/// each kind's `parse` function.
pub fn parse_options<C: DeserializeOwned + Serialize + Default, T: ?Sized>(options: &toml::Table, boxed: fn(C) -> Box<T>) -> Result<Box<T>, ConfigError> {
    parse_section::<C>(options).map(boxed)
}

/// A plugin's options as a table, `type` included.
fn options_table<T: ?Sized + Serialize>(config: &T) -> toml::Table {
    toml::Table::try_from(config).expect("plugin options serialise to a TOML table")
}

/// The config value that selects a plugin of `T`'s kind with its options (`agent.critic`).
///
/// In a config, a string names a plugin with every option at its default (`critic = "mlp"`);
/// a table gives its `type` and any options (`critic = { type = "layernorm-mlp", eps = 1e-5 }`).
/// It is written back the same way: a plugin without options as its name.
pub struct Choice<T: ?Sized>(pub Box<T>);

impl<T: ?Sized + PluginConfig> Choice<T> {
    /// The plugin's registered name (`"mlp"`).
    pub fn name(&self) -> &'static str {
        self.0.name()
    }
}

impl<T: ?Sized> Clone for Choice<T>
where
    Box<T>: Clone,
{
    fn clone(&self) -> Self {
        Self(self.0.clone())
    }
}

impl<T: ?Sized> fmt::Debug for Choice<T>
where
    Box<T>: fmt::Debug,
{
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl<T: ?Sized> PartialEq for Choice<T>
where
    T: Serialize,
{
    fn eq(&self, other: &Self) -> bool {
        options_table(&*self.0) == options_table(&*other.0)
    }
}

impl<T: ?Sized + PluginConfig> Serialize for Choice<T>
where
    T: Serialize,
{
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let table = options_table(&*self.0);
        if table.len() == 1 {
            serializer.serialize_str(self.name())
        } else {
            table.serialize(serializer)
        }
    }
}

impl<'de, T: ?Sized + PluginConfig + 'static> Deserialize<'de> for Choice<T>
where
    Box<T>: DeserializeOwned,
    T: Serialize,
    Registration<T>: inventory::Collect,
{
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let value = toml::Value::deserialize(deserializer)?;
        let table = match value {
            toml::Value::String(name) => toml::Table::from_iter([("type".to_owned(), toml::Value::String(name))]),
            toml::Value::Table(table) => table,
            other => {
                return Err(serde::de::Error::custom(format!("expected a {} name or a table of its `type` and options, got {}", T::KIND, other.type_str())))
            }
        };
        parse_plugin::<T>(table).map(Self).map_err(|e| serde::de::Error::custom(option_error(&e)))
    }
}

/// A plugin of `T`'s kind from a table of its `type` and options, validated: the registered
/// plugin of that `type` parses its options itself.
///
/// # Errors
/// About `type` (missing: path ""; unknown, with the registered ones: path `type`), or about
/// an option (its path: `eps`, `critic.eps`).
pub fn parse_plugin<T: ?Sized + PluginConfig + Serialize + 'static>(mut table: toml::Table) -> Result<Box<T>, ConfigError>
where
    Registration<T>: inventory::Collect,
{
    let Some(name) = table.get("type").and_then(toml::Value::as_str) else {
        return Err(ConfigError::new("", format!("a {} table needs a `type`, one of: {}", T::KIND, registry::names::<Registration<T>>().join(", "))));
    };
    let plugin = registry::find::<Registration<T>>(name).map_err(|e| ConfigError::new("type", e.to_string()))?;
    table.remove("type");
    // Not typetag's deserialisation by `type`: serde fills a flattened part from that part's own
    // `Default` (SAC's shared keys would get TD3's 400-300 networks and lr 1e-3) and takes
    // unknown keys silently. The plugin's parse starts from the plugin's defaults and names an
    // unknown or bad option.
    let config = (plugin.parse)(&table)?;
    config.validate()?;
    Ok(config)
}

/// A plugin's options as a table without `type`: what a resolved config records.
pub fn options_without_type<T: ?Sized + Serialize>(config: &T) -> toml::Table {
    let mut table = options_table(config);
    table.remove("type");
    table
}

/// An error about a plugin's option, for a message placed at the plugin's key: "option `eps`
/// must be positive".
pub fn option_error(error: &ConfigError) -> String {
    if error.message.starts_with("unknown field") {
        return error.message.replacen("unknown field", "unknown option", 1).replace("there are no fields", "this plugin has no options");
    }
    match error.path.as_str() {
        "" | "type" => error.message.clone(),
        path if error.message.starts_with("must") => format!("option `{path}` {}", error.message),
        path => format!("option `{path}`: {}", error.message),
    }
}
