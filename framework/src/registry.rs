//! The plugin registry: everything registered with `inventory::submit!`, looked up by name.
//!
//! A crate's registrations only reach a binary if the binary links that crate: the linker drops
//! crates nothing references. Binaries therefore call each plugin crate's `link()` function.

use crate::agent::AlgorithmPlugin;
use crate::critic::CriticPlugin;
use crate::env::EnvPlugin;
use crate::replay_buffer::ReplayBufferPlugin;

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
}

macro_rules! plugin_kind {
    ($ty:ty, $kind:literal) => {
        impl Plugin for $ty {
            const KIND: &'static str = $kind;
            fn name(&self) -> &'static str {
                self.name
            }
            fn description(&self) -> &'static str {
                self.description
            }
            fn all() -> Vec<&'static Self> {
                let mut all: Vec<&'static Self> = inventory::iter::<$ty>.into_iter().collect();
                all.sort_by_key(|p| p.name);
                all
            }
        }
    };
}

plugin_kind!(AlgorithmPlugin, "algorithm");
plugin_kind!(CriticPlugin, "critic");
plugin_kind!(ReplayBufferPlugin, "replay buffer");
plugin_kind!(EnvPlugin, "env");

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

/// Names of every registration of a kind, sorted.
pub fn names<P: Plugin>() -> Vec<&'static str> {
    P::all().iter().map(|p| p.name()).collect()
}

/// The text `d2q list` prints: every plugin of every kind with its description.
pub fn listing() -> String {
    fn section<P: Plugin>(out: &mut String, title: &str) {
        out.push_str(title);
        out.push('\n');
        let all = P::all();
        let width = all.iter().map(|p| p.name().len()).max().unwrap_or(0);
        for p in all {
            out.push_str(&format!("  {:width$}  {}\n", p.name(), p.description()));
        }
    }
    let mut out = String::new();
    section::<AlgorithmPlugin>(&mut out, "algorithms (algo = ...)");
    section::<CriticPlugin>(&mut out, "critics (agent.critic = ...)");
    section::<ReplayBufferPlugin>(&mut out, "replay buffers (agent.replay_buffer = ...)");
    section::<EnvPlugin>(&mut out, "envs (env = ...)");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
