//! The `d2q` binary.

fn main() -> std::process::ExitCode {
    d2q_cli::main_with_plugins()
}
