//! d2q's command line with the layer-normalised critic linked in:
//! `d2q-layernorm train --algo d2q --set agent.critic=layernorm-mlp`.

fn main() -> std::process::ExitCode {
    d2q_layernorm_critic::link();
    d2q_cli::main_with_plugins()
}
