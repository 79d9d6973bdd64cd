//! The `d2q` command line, as a library so other binaries (a user's plugin crate, the tests) can
//! run it with their own plugins linked in.
//!
//! `train` and `list` live here; the experiment commands have a file each: `sweep.rs` (with
//! `sweep_file.rs`, `sweep_plan.rs` and `manifest.rs`), `report.rs` and `plot.rs`, which read runs
//! through `run_set.rs` and `run_record.rs` and compute with `statistics.rs`.

pub mod manifest;
pub mod output_file;
pub mod plot;
pub mod report;
pub mod run_record;
pub mod run_set;
pub mod statistics;
pub mod sweep;
pub mod sweep_file;
pub mod sweep_plan;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use d2q_framework::config::{self, Override};
use d2q_framework::registry;
use d2q_framework::run_dir::RunDir;
use d2q_framework::trainer::{self, TrainOptions};

/// d2q: deep RL for continuous control (D2Q, TD3, DDPG) on libtorch.
#[derive(Debug, Parser)]
#[command(name = "d2q", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train an agent; writes config, metrics and weights into a run directory.
    Train(TrainArgs),
    /// List every registered algorithm, critic, replay buffer and env.
    List,
    /// Train a grid of configs over seeds as parallel runs in a sweep directory; again: resume it.
    Sweep(sweep::SweepArgs),
    /// Tables of results (the paper's Table 1) from run and sweep directories, Markdown and CSV.
    Report(report::ReportArgs),
    /// Learning curves and lambda ablations from run and sweep directories, PNG and SVG.
    Plot(plot::PlotArgs),
}

/// Arguments of `d2q train`. Flags override the config file; `--set` overrides both.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// TOML config file (see configs/); without one, every key takes its default.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Algorithm plugin (`algo`), for example td3.
    #[arg(long)]
    pub algo: Option<String>,
    /// Env plugin (`env`), for example Pendulum-v1.
    #[arg(long)]
    pub env: Option<String>,
    /// Environment steps to train (`steps`).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed of the run (`seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override any config key, for example --set agent.batch_size=256 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_override)]
    pub overrides: Vec<Override>,
    /// Run directory [default: a new folder runs/<algo>-<env>-seed<seed>].
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Overwrite the files of an existing run in --run-dir.
    #[arg(long)]
    pub force: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

pub(crate) fn parse_override(s: &str) -> Result<Override, String> {
    s.parse()
}

/// Makes sure every plugin crate's registrations are linked into this binary.
pub fn link_plugins() {
    d2q_algorithms::link();
    d2q_envs::link();
}

impl TrainArgs {
    /// The flags as overrides, in front of the `--set` ones so that `--set` wins.
    fn overrides(&self) -> Vec<Override> {
        let mut overrides = Vec::new();
        let mut flag = |key: &str, value: Option<(toml::Value, String)>| {
            if let Some((value, raw)) = value {
                overrides.push(Override::new(key, value, format!("--{key} {raw}")));
            }
        };
        let text = |v: &Option<String>| v.clone().map(|s| (toml::Value::String(s.clone()), s));
        let integer = |v: Option<u64>| v.map(|n| (toml::Value::Integer(n as i64), n.to_string()));
        flag("algo", text(&self.algo));
        flag("env", text(&self.env));
        flag("steps", integer(self.steps));
        flag("seed", integer(self.seed));
        overrides.extend(self.overrides.iter().cloned());
        overrides
    }
}

/// Runs `d2q train`; prints the run directory and the final evaluation.
pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let resolved = config::load(args.config.as_deref(), &args.overrides())?;
    let run_dir = args.run_dir.clone().unwrap_or_else(|| config::default_run_dir(&resolved.run));
    let run = &resolved.run;
    RunDir::ensure_free(&run_dir, args.force)?;
    eprintln!("training {} on {} for {} steps (seed {}) into {}", run.algo, run.env, run.steps, run.seed, run_dir.display());
    let summary = trainer::train(&resolved, &run_dir, &TrainOptions { progress: !args.quiet, force: args.force })?;
    let last = summary.final_eval();
    println!(
        "final evaluation at step {}: return {:.1} ± {:.1} over {} episodes ({:.0} steps/s); run directory {}",
        last.step,
        last.return_mean,
        last.return_std,
        run.eval_episodes,
        summary.steps_per_sec,
        run_dir.display()
    );
    Ok(())
}

/// Parses `args` and runs the command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    link_plugins();
    match cli.command {
        Command::Train(args) => train(&args),
        Command::List => {
            print!("{}", registry::listing());
            Ok(())
        }
        Command::Sweep(args) => sweep::sweep(&args),
        Command::Report(args) => report::report(&args),
        Command::Plot(args) => plot::plot(&args),
    }
}

/// The whole program: parse, run, print a one-line error and exit 1 on failure.
pub fn main_with_plugins() -> std::process::ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(err) => err.exit(),
    };
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {}", one_line(&format!("{err:#}")));
            std::process::ExitCode::FAILURE
        }
    }
}

/// Joins a multi-line message into one line.
fn one_line(message: &str) -> String {
    message.lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(" ")
}
