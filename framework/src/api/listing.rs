//! The text `d2q list` prints: every plugin of every kind, with its description and options.

use crate::api::agent::AlgorithmPlugin;
use crate::api::critic::CriticPlugin;
use crate::api::env::EnvPlugin;
use crate::api::registry::Plugin;
use crate::api::replay_buffer::ReplayBufferPlugin;

/// `options: a = 1, b = 2, ...` in lines of at most 100 characters, each indented by `indent`
/// spaces, broken between options.
fn options_lines(options: &toml::Table, indent: usize) -> String {
    let (mut out, mut line) = (String::new(), String::from("options:"));
    let count = options.len();
    for (i, (key, value)) in options.iter().enumerate() {
        let item = format!("{key} = {value}{}", if i + 1 < count { "," } else { "" });
        if indent + line.len() + 1 + item.len() > 100 {
            out.push_str(&format!("{:indent$}{line}\n", ""));
            line = String::from("        ");
        } else {
            line.push(' ');
        }
        line.push_str(&item);
    }
    out.push_str(&format!("{:indent$}{line}\n", ""));
    out
}

/// The text `d2q list` prints: every plugin of every kind with its description and options.
pub fn listing() -> String {
    fn section<P: Plugin>(out: &mut String, title: &str) {
        out.push_str(title);
        out.push('\n');
        let all = P::all();
        let width = all.iter().map(|p| p.name().len()).max().unwrap_or(0);
        for p in all {
            out.push_str(&format!("  {:width$}  {}\n", p.name(), p.description()));
            if let Some(options) = p.options().filter(|o| !o.is_empty()) {
                out.push_str(&options_lines(&options, width + 4));
            }
        }
    }
    let mut out = String::new();
    section::<AlgorithmPlugin>(&mut out, "algorithms (algo = ...)");
    section::<CriticPlugin>(&mut out, "critics (agent.critic = ...)");
    section::<ReplayBufferPlugin>(&mut out, "replay buffers (agent.replay_buffer = ...)");
    section::<EnvPlugin>(&mut out, "envs (env = ...)");
    out
}
