//! The registry holds every plugin d2q ships, once the plugin crates are linked.

use d2q_framework::registry::{self, names};
use d2q_framework::{AlgorithmPlugin, CriticPlugin, EnvPlugin, ReplayBufferPlugin};

#[test]
fn registry_holds_every_expected_plugin() {
    d2q_cli::link_plugins();
    assert_eq!(names::<AlgorithmPlugin>(), ["d2q", "ddpg", "td3"]);
    assert!(names::<CriticPlugin>().contains(&"mlp"));
    assert!(names::<ReplayBufferPlugin>().contains(&"uniform"));
    assert!(names::<EnvPlugin>().contains(&"Pendulum-v1"));
    let listing = registry::listing();
    for name in ["td3", "d2q", "ddpg", "mlp", "uniform", "Pendulum-v1"] {
        assert!(listing.lines().any(|l| l.trim_start().starts_with(name)), "`d2q list` shows {name}:\n{listing}");
    }
}

#[test]
fn unknown_names_list_the_known_ones() {
    d2q_cli::link_plugins();
    let err = registry::find::<AlgorithmPlugin>("td4").unwrap_err().to_string();
    assert!(err.starts_with("unknown algorithm `td4`; known: ") && err.contains("td3"), "{err}");
}
