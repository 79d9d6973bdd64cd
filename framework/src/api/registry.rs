//! The plugin registry: everything registered with `inventory::submit!`, looked up by name.
//!
//! A crate's registrations only reach a binary if the binary links that crate: the linker drops
//! crates nothing references. Binaries therefore call each plugin crate's `link()` function.

use crate::api::env::EnvPlugin;

/// A kind of plugin, with its registrations reachable by name.
pub trait Plugin: 'static + Sized {
    /// What the kind is called in messages ("algorithm", "env", ...).
    const KIND: &'static str;
    /// The registered name.
    fn name(&self) -> &'static str;
    /// The one-line description.
    fn description(&self) -> &'static str;
    /// Every registration of this kind, sorted by name.
    fn all() -> Vec<&'static Self>;
    /// The plugin's options with their defaults, for `d2q list`; `None` when it has none.
    fn options(&self) -> Option<toml::Table> {
        None
    }
}

impl Plugin for EnvPlugin {
    const KIND: &'static str = "env";
    fn name(&self) -> &'static str {
        self.name
    }
    fn description(&self) -> &'static str {
        self.description
    }
    fn all() -> Vec<&'static Self> {
        let mut all: Vec<&'static Self> = inventory::iter::<EnvPlugin>.into_iter().collect();
        all.sort_by_key(|p| p.name);
        all
    }
}

/// A name that no plugin of the kind registered.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} `{name}`; known: {}", known.join(", "))]
pub struct UnknownName {
    /// The plugin kind.
    pub kind: &'static str,
    /// The name asked for.
    pub name: String,
    /// Every registered name of that kind.
    pub known: Vec<&'static str>,
}

/// The registration called `name`, or an error listing the known ones.
pub fn find<P: Plugin>(name: &str) -> Result<&'static P, UnknownName> {
    let all = P::all();
    all.iter().find(|p| p.name() == name).copied().ok_or_else(|| UnknownName {
        kind: P::KIND,
        name: name.to_owned(),
        known: all.iter().map(|p| p.name()).collect(),
    })
}

/// The env plugin serving `name`: an exact registration, or a family whose prefix (`gym:`)
/// `name` starts with. The error lists the native envs and the families.
pub fn find_env(name: &str) -> Result<&'static EnvPlugin, UnknownName> {
    let all = EnvPlugin::all();
    let exact = all.iter().find(|p| p.name == name && !p.name.ends_with(':'));
    let family = || all.iter().find(|p| p.name.ends_with(':') && name.starts_with(p.name) && name.len() > p.name.len());
    exact.or_else(family).copied().ok_or_else(|| UnknownName {
        kind: EnvPlugin::KIND,
        name: name.to_owned(),
        known: all.iter().map(|p| if p.name.ends_with(':') { family_hint(p.name) } else { p.name }).collect(),
    })
}

/// How a family shows in the list of known envs (`gym:<id> for any Gymnasium env`).
fn family_hint(prefix: &'static str) -> &'static str {
    match prefix {
        "gym:" => "gym:<id> (any Gymnasium env, bridged through Python)",
        other => other,
    }
}

/// Names of every registration of a kind, sorted.
pub fn names<P: Plugin>() -> Vec<&'static str> {
    P::all().iter().map(|p| p.name()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::critic::CriticPlugin;
    use crate::api::listing::listing;
    use crate::api::replay_buffer::ReplayBufferPlugin;

    #[test]
    fn framework_plugins_are_registered_and_unknown_names_list_the_known_ones() {
        assert!(find::<CriticPlugin>("mlp").is_ok());
        assert!(find::<ReplayBufferPlugin>("uniform").is_ok());
        let err = find::<CriticPlugin>("transformer").unwrap_err();
        assert_eq!(err.kind, "critic");
        assert!(err.known.contains(&"mlp"));
        assert!(err.to_string().starts_with("unknown critic `transformer`; known: "), "{err}");
        assert!(listing().contains("  mlp  "));
    }

    fn build_nothing(_: &str, _: &toml::Table) -> Result<Box<dyn crate::Env>, crate::ConfigError> {
        Err(crate::ConfigError::new("", "test plugin"))
    }

    inventory::submit! { EnvPlugin { name: "Test-v0", description: "test env", build: build_nothing } }
    inventory::submit! { EnvPlugin { name: "testfamily:", description: "test env family", build: build_nothing } }

    #[test]
    fn envs_are_found_by_exact_name_or_by_family_prefix() {
        assert_eq!(find_env("Test-v0").unwrap().name, "Test-v0");
        assert_eq!(find_env("testfamily:Anything-v3").unwrap().name, "testfamily:");
        let err = find_env("testfamily:").unwrap_err();
        assert!(err.known.contains(&"Test-v0") && err.known.contains(&"testfamily:"), "{err}");
        assert!(find_env("Test-v1").is_err());
    }
}
