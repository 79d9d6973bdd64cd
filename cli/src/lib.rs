//! The `d2q` command line, as a library so other binaries (a user's plugin crate, the tests) can
//! run it with their own plugins linked in.
//!
//! `train` and `list` live here; the experiment commands have a file each: `sweep.rs` (with
//! `sweep_file.rs`, `sweep_plan.rs`, `manifest.rs` and, for Ray clusters, `sweep_ray.rs`),
//! `report.rs` and `plot.rs`, which read runs
//! through `run_set.rs` and `run_record.rs` and compute with `statistics.rs`.

pub mod eval;
pub mod gif_video;
pub mod interval_plot;
pub mod manifest;
pub mod metric_report;
pub mod metric_series;
pub mod new_plugin;
pub mod output_file;
pub mod plot;
pub mod published_results;
pub mod report;
pub mod run_record;
pub mod run_set;
pub mod statistics;
pub mod sweep;
pub mod sweep_file;
pub mod sweep_plan;
pub mod sweep_ray;

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use clap::{Parser, Subcommand};
use d2q_framework::config::{self, Override};
use d2q_framework::run::dir_lock::DirLock;
use d2q_framework::run_dir::RunDir;
use d2q_framework::trainer::{self, Interrupted, TrainOptions};

/// d2q: deep RL for continuous control (D2Q, TD3, DDPG) on libtorch.
#[derive(Debug, Parser)]
#[command(name = "d2q", version = env!("D2Q_VERSION"), about)]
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
    /// Tables of results (the paper's Table 1, any logged metric, comparisons with intervals) from run and sweep directories, Markdown and CSV.
    Report(report::ReportArgs),
    /// Learning curves (of the return or any logged metric), lambda ablations and estimates with intervals, PNG and SVG.
    Plot(plot::PlotArgs),
    /// Evaluate a trained policy: mean ± std of the return over N episodes, one CSV row per episode.
    Eval(eval::EvalArgs),
    /// Train one run of a sweep directory, resuming it if it has a checkpoint (what each Ray
    /// task of `d2q sweep --backend ray` runs on its node).
    #[command(hide = true)]
    SweepRun(sweep::SweepRunArgs),
    /// Write a critic plugin crate that builds outside this repository (its own binary, d2q's CLI with the critic linked in).
    NewPlugin(new_plugin::NewPluginArgs),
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
    /// Continue the run in RUN_DIR from its newest good checkpoint, with its config.toml (or
    /// --config); --steps and --set may change only what a resumed run may change (steps,
    /// logging, evaluation, checkpoints, threads, device).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["run_dir", "force"])]
    pub resume: Option<PathBuf>,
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
    let (config_file, run_dir) = match &args.resume {
        Some(dir) => {
            let saved = dir.join("config.toml");
            anyhow::ensure!(saved.is_file(), "--resume {}: no run there (no config.toml); give the directory of an earlier `d2q train`", dir.display());
            (Some(args.config.clone().unwrap_or(saved)), Some(dir.clone()))
        }
        None => (args.config.clone(), args.run_dir.clone()),
    };
    let resolved = config::load(config_file.as_deref(), &args.overrides())?;
    let run_dir = run_dir.unwrap_or_else(|| config::default_run_dir(&resolved.run));
    let run = &resolved.run;
    // The trainer holds the run's lock; asking first keeps a refused writer to its one line.
    drop(DirLock::acquire(&run_dir, "run directory")?);
    if args.resume.is_none() {
        RunDir::ensure_free(&run_dir, args.force)?;
        let memory = d2q_framework::api::memory::human(resolved.memory);
        eprintln!("training {} on {} for {} steps (seed {}; about {memory} of memory) into {}", run.algo, run.env, run.steps, run.seed, run_dir.display());
    }
    let options =
        TrainOptions { progress: !args.quiet, force: args.force, resume: args.resume.is_some(), interrupt: Some(interrupt_flag()?), stop_after: None };
    let summary = trainer::train(&resolved, &run_dir, &options)?;
    let last = summary.final_eval();
    let speed = if summary.steps_trained > 0 { format!(" ({:.0} steps/s)", summary.steps_per_sec) } else { String::new() };
    println!(
        "final evaluation at step {}: return {:.1} ± {:.1} over {} episodes{speed}; run directory {}",
        last.step,
        last.return_mean,
        last.return_std,
        run.eval_episodes,
        run_dir.display()
    );
    Ok(())
}

/// A flag that Ctrl-C (SIGINT) and SIGTERM set, so the trainer stops after its current step
/// with a checkpoint. A second signal while the first is handled ends the process at once.
pub(crate) fn interrupt_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registered first, so it sees the flag as the previous signal left it.
        signal_hook::flag::register_conditional_shutdown(signal, EXIT_INTERRUPTED, Arc::clone(&flag))?;
        signal_hook::flag::register(signal, Arc::clone(&flag))?;
    }
    Ok(flag)
}

/// Exit status of an interrupted run (128 + SIGINT, as shells report a Ctrl-C).
pub const EXIT_INTERRUPTED: i32 = 130;

/// Parses `args` and runs the command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    link_plugins();
    match cli.command {
        Command::Train(args) => train(&args),
        Command::List => {
            print!("{}", d2q_framework::api::listing::listing());
            Ok(())
        }
        Command::Sweep(args) => sweep::sweep(&args),
        Command::Report(args) => report::report(&args),
        Command::Plot(args) => plot::plot(&args),
        Command::Eval(args) => eval::eval(&args),
        Command::SweepRun(args) => sweep::sweep_run(&args),
        Command::NewPlugin(args) => new_plugin::new_plugin(&args),
    }
}

/// The whole program: parse, run, print a one-line error and exit 1 on failure.
pub fn main_with_plugins() -> std::process::ExitCode {
    report_file_size_limits_as_errors();
    if let Some(commit) = option_env!("D2Q_COMMIT") {
        d2q_framework::run::machine::set_build_commit(commit);
    }
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(err) => return usage_error(err),
    };
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => match err.downcast_ref::<Interrupted>() {
            Some(interrupted) => {
                eprintln!("{interrupted}");
                std::process::ExitCode::from(EXIT_INTERRUPTED as u8)
            }
            None => {
                eprintln!("error: {}", one_line(&format!("{err:#}")));
                std::process::ExitCode::FAILURE
            }
        },
    }
}

/// A write past the file-size limit (`ulimit -f`) kills the process with SIGXFSZ by default,
/// mid-write and without a word; ignored, the write fails with EFBIG instead, and the run stops
/// with one line naming the file, like any other write error (a full disk, EIO).
#[allow(unsafe_code)]
fn report_file_size_limits_as_errors() {
    use nix::sys::signal::{signal, SigHandler, Signal};
    // SAFETY: sets SIGXFSZ's disposition to "ignore" before any other thread exists; no
    // handler code runs.
    let _ = unsafe { signal(Signal::SIGXFSZ, SigHandler::SigIgn) };
}

/// Help and version go out as clap writes them; a bad argument as clap's first line (`error:
/// invalid value ...`, `error: unexpected argument ...`) and where to read more, with exit code 1
/// as every other bad input.
fn usage_error(err: clap::Error) -> std::process::ExitCode {
    use clap::error::ErrorKind;
    if matches!(err.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand) {
        err.exit();
    }
    let text = err.render().to_string();
    eprintln!("{} (d2q help shows the commands, d2q COMMAND --help their flags)", text.lines().next().unwrap_or("error: bad arguments").trim_end());
    std::process::ExitCode::FAILURE
}

/// Joins a multi-line message into one line.
pub(crate) fn one_line(message: &str) -> String {
    message.lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(" ")
}
