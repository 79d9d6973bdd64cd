//! `d2q sweep`: a grid of configs over seeds, each run an independent `d2q train` process, run
//! in parallel into one sweep directory; running the same sweep again skips finished runs.
//!
//! The steps, in order: read the sweep file and the flags; resolve every run's config (so a bad
//! grid key or value fails before anything is written); check what the sweep directory already
//! holds; write the manifest and the runs' configs; train the runs that are not finished,
//! `--jobs` at a time, with a live view of each and the sweep's ETA.

use std::collections::VecDeque;
use std::fs::{self, File};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use d2q_framework::checkpoint::Checkpoints;
use d2q_framework::config::{Override, RunConfig};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::manifest::{Axis, Manifest, ManifestRun, RunStatus};
use crate::run_record::{config_differences, is_run_dir, RunRecord};
use crate::sweep_file;
use crate::sweep_plan::{self, GridAxis, PlannedRun, Seeds};

/// Arguments of `d2q sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// Config file, optionally with a [sweep] table of seeds and grid (see configs/paper-table1.toml).
    #[arg(value_name = "CONFIG")]
    pub config: PathBuf,
    /// Seeds of every grid point: a range START..END (END excluded) or a list, for example 0..5 or 0,3,7 [default: the file's [sweep] seeds, else the config's seed].
    #[arg(long, value_name = "SEEDS")]
    pub seeds: Option<String>,
    /// A grid axis: KEY=V1,V2,... (repeatable); every value of every axis is crossed with every other. Replaces the file's axis of the same key.
    #[arg(long = "grid", value_name = "KEY=V1,V2,...")]
    pub grid: Vec<String>,
    /// Override a config key in every run, for example --set steps=100000 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = crate::parse_override)]
    pub overrides: Vec<Override>,
    /// Runs trained at once, one torch thread each [default: the number of cores].
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
    /// Sweep directory [default: sweeps/<config file name without .toml>].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// List the runs and what would happen to each, then stop; writes nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// No live view; one line per finished run instead.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Builds the plan from the file and the flags: file < `threads = 1` < `--set` < grid < seed.
fn plan(args: &SweepArgs) -> anyhow::Result<(Vec<GridAxis>, Option<Seeds>, Vec<PlannedRun>)> {
    let file = sweep_file::read(&args.config)?;
    let mut base = file.base;
    base.push(Override::new("threads", toml::Value::Integer(1), "d2q sweep's threads = 1"));
    base.extend(args.overrides.iter().cloned());
    let mut axes = file.grid;
    let mut from_flags: Vec<String> = Vec::new();
    for arg in &args.grid {
        let axis = GridAxis::parse(arg)?;
        anyhow::ensure!(!from_flags.contains(&axis.key), "--grid {arg}: `{}` has a --grid already; list all its values in one --grid", axis.key);
        from_flags.push(axis.key.clone());
        match axes.iter_mut().find(|a| a.key == axis.key) {
            Some(existing) => *existing = axis,
            None => axes.push(axis),
        }
    }
    let seeds = match &args.seeds {
        Some(text) => {
            let origin = format!("--seeds {text}");
            Some(Seeds { seeds: sweep_plan::parse_seeds(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?, origin })
        }
        None => file.seeds,
    };
    let runs = sweep_plan::plan(&base, &axes, seeds.as_ref())?;
    Ok((axes, seeds, runs))
}

/// The default sweep directory: `sweeps/<file stem>`.
fn default_sweep_dir(config: &Path) -> PathBuf {
    let stem = config.file_stem().map_or("sweep".into(), |s| s.to_string_lossy().into_owned());
    Path::new("sweeps").join(stem)
}

/// What the sweep directory already holds for one planned run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Found {
    /// No run files: train it.
    Nothing,
    /// An unfinished run of the same config with a checkpoint before its end: resume it.
    Resumable,
    /// An unfinished run of the same config without a usable checkpoint: train it again from
    /// scratch (with `--force`).
    Unfinished,
    /// A finished run of the same config: skip it.
    Finished,
}

/// Checks the sweep directory against the plan, before anything is written: an earlier sweep in
/// it must be a subset of this one with the same configs, and a run directory's files must come
/// from the config planned for it.
fn survey(dir: &Path, runs: &[PlannedRun]) -> anyhow::Result<Vec<Found>> {
    let manifest = Manifest::read(dir)?;
    if manifest.is_none() && dir.is_dir() && fs::read_dir(dir)?.next().is_some() {
        anyhow::bail!("{} exists and is not a sweep directory (it has no sweep.json); choose another --out", dir.display());
    }
    let differ = |name: &str, what: &str, planned: &PlannedRun, found: &RunConfig| -> anyhow::Error {
        let diff = config_differences(found, &planned.config, |_| true);
        anyhow::anyhow!(
            "sweep directory {}: run `{name}` {what} with a different config ({}, there vs now); use another --out, or the same grid, seeds and --set as before",
            dir.display(),
            diff.first().map_or("same keys", String::as_str)
        )
    };
    for old in manifest.iter().flat_map(|m| &m.runs) {
        let Some(planned) = runs.iter().find(|r| r.name == old.name) else {
            anyhow::bail!(
                "sweep directory {} holds run `{}`, which this sweep does not plan; use the same grid, seeds and --set as before (a sweep may only grow), or another --out",
                dir.display(),
                old.name
            );
        };
        // A config file that is missing or unreadable (an interrupted first start) is rewritten.
        let text = fs::read_to_string(dir.join(&old.config)).ok();
        if let Some(config) = text.and_then(|t| toml::from_str::<RunConfig>(&t).ok()) {
            if config != planned.config {
                return Err(differ(&old.name, "was planned", planned, &config));
            }
        }
    }
    runs.iter()
        .map(|planned| {
            let run_dir = dir.join("runs").join(&planned.name);
            if !is_run_dir(&run_dir) {
                return Ok(Found::Nothing);
            }
            match RunRecord::read(&run_dir) {
                Ok(record) if record.is_finished() && record.config != planned.config => Err(differ(&planned.name, "is finished", planned, &record.config)),
                Ok(record) if record.is_finished() => Ok(Found::Finished),
                // An interrupted run continues from its newest checkpoint; half-written files
                // without one are trained again.
                _ => {
                    let newest = Checkpoints::new(&run_dir, 1).list()?.last().map(|(step, _)| *step);
                    Ok(if newest.is_some_and(|step| step < planned.config.steps) { Found::Resumable } else { Found::Unfinished })
                }
            }
        })
        .collect()
}

/// Runs `d2q sweep`.
pub fn sweep(args: &SweepArgs) -> anyhow::Result<()> {
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    anyhow::ensure!(jobs >= 1, "--jobs 0: at least one run must train at a time; give --jobs 1 or more");
    let (axes, seeds, runs) = plan(args)?;
    let dir = args.out.clone().unwrap_or_else(|| default_sweep_dir(&args.config));
    let found = survey(&dir, &runs)?;
    let to_train: Vec<usize> = (0..runs.len()).filter(|&i| found[i] != Found::Finished).collect();

    if args.dry_run {
        for (run, found) in runs.iter().zip(&found) {
            let what = match found {
                Found::Nothing => "train",
                Found::Resumable => "resume (unfinished, has a checkpoint)",
                Found::Unfinished => "train again (unfinished)",
                Found::Finished => "skip (finished)",
            };
            println!("{}  {what}", run.name);
        }
        println!("{} runs in {}: {} to train, {} finished", runs.len(), dir.display(), to_train.len(), runs.len() - to_train.len());
        return Ok(());
    }

    let grid = axes.iter().map(|a| Axis { key: a.key.clone(), values: a.values.iter().map(|v| v.value.clone()).collect() }).collect();
    let manifest_runs = runs
        .iter()
        .zip(&found)
        .map(|(run, found)| ManifestRun {
            name: run.name.clone(),
            point: run.point.clone(),
            seed: run.config.seed,
            run_dir: Path::new("runs").join(&run.name),
            config: Path::new("configs").join(format!("{}.toml", run.name)),
            status: if *found == Found::Finished { RunStatus::Finished } else { RunStatus::Pending },
            error: None,
        })
        .collect();
    let mut manifest = Manifest::new(Some(args.config.display().to_string()), grid, seeds.map(|s| s.seeds).unwrap_or_default(), manifest_runs);
    // The manifest first: a directory with one is recognised as this sweep if anything below fails.
    manifest.write(&dir)?;
    for (run, entry) in runs.iter().zip(&manifest.runs) {
        let path = dir.join(&entry.config);
        crate::output_file::write_all_or_nothing(&[(path, run.config.to_toml().into_bytes())])?;
    }
    fs::create_dir_all(dir.join("logs")).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.join("logs").display()))?;

    // Ctrl-C or SIGTERM: start no more runs, pass it on to the running ones (which checkpoint
    // and exit) and wait for them.
    let interrupt = crate::interrupt_flag()?;
    let trained = train_all(&dir, &runs, &found, &to_train, &mut manifest, &Pool { jobs, quiet: args.quiet, interrupt: &interrupt })?;
    if interrupt.load(Ordering::SeqCst) {
        let left = manifest.runs.iter().filter(|r| r.status == RunStatus::Pending).count();
        anyhow::bail!("sweep {} interrupted: {trained} runs trained now, {left} left; run the same command again to resume them", dir.display());
    }
    let failed: Vec<&ManifestRun> = manifest.runs.iter().filter(|r| r.status == RunStatus::Failed).collect();
    println!(
        "sweep {}: {} runs: {} trained now, {} already finished, {} failed; tables: d2q report {}; plots: d2q plot {}",
        dir.display(),
        runs.len(),
        trained,
        runs.len() - to_train.len(),
        failed.len(),
        dir.display(),
        dir.display()
    );
    if let Some(first) = failed.first() {
        anyhow::bail!(
            "{} of {} runs failed, the first `{}`: {} (log: {}); fix it and run the same command again to train the failed ones",
            failed.len(),
            runs.len(),
            first.name,
            first.error.as_deref().unwrap_or("no error message"),
            dir.join("logs").join(format!("{}.log", first.name)).display()
        );
    }
    Ok(())
}

/// A training process of the sweep.
struct Job {
    index: usize,
    child: Child,
    bar: ProgressBar,
    started: Instant,
    /// Whether the sweep's interruption was passed on to this run.
    stopped: bool,
}

/// How the runs of a sweep are trained.
struct Pool<'a> {
    /// Processes at once.
    jobs: usize,
    /// No live view.
    quiet: bool,
    /// Set by Ctrl-C or SIGTERM: start no more runs.
    interrupt: &'a AtomicBool,
}

/// Trains the runs `to_train` with at most `pool.jobs` processes at once; returns how many
/// finished.
fn train_all(dir: &Path, runs: &[PlannedRun], found: &[Found], to_train: &[usize], manifest: &mut Manifest, pool: &Pool<'_>) -> anyhow::Result<usize> {
    let Pool { jobs, quiet, interrupt } = *pool;
    let exe = std::env::current_exe().map_err(|e| anyhow::anyhow!("cannot find the d2q executable to start the runs: {e}"))?;
    let view = LiveView::new(quiet, to_train.iter().map(|&i| runs[i].config.steps).sum(), to_train.len());
    let mut queue: VecDeque<usize> = to_train.iter().copied().collect();
    let (mut running, mut steps_done, mut trained): (Vec<Job>, u64, usize) = (Vec::new(), 0, 0);
    loop {
        while running.len() < jobs {
            if interrupt.load(Ordering::SeqCst) {
                break;
            }
            let Some(index) = queue.pop_front() else { break };
            let run = &runs[index];
            match spawn(&exe, dir, &manifest.runs[index], found[index]) {
                Ok(child) => {
                    manifest.runs[index].status = RunStatus::Running;
                    running.push(Job { index, child, bar: view.add_run(&run.name, run.config.steps), started: Instant::now(), stopped: false });
                }
                Err(err) => {
                    manifest.runs[index].status = RunStatus::Failed;
                    manifest.runs[index].error = Some(format!("{err:#}"));
                }
            }
            manifest.write(dir)?;
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(250));
        if interrupt.load(Ordering::SeqCst) {
            for job in running.iter_mut().filter(|job| !job.stopped) {
                stop(&job.child);
                job.stopped = true;
            }
        }
        let mut still_running = Vec::with_capacity(running.len());
        for mut job in running {
            let entry = &mut manifest.runs[job.index];
            let run_dir = dir.join(&entry.run_dir);
            let Some(status) = job.child.try_wait()? else {
                if let Some(progress) = read_progress(&run_dir) {
                    job.bar.set_position(progress.step);
                    if let Some(eval) = progress.last_eval {
                        job.bar.set_message(format!("eval {eval:.1}"));
                    }
                }
                still_running.push(job);
                continue;
            };
            let record = RunRecord::read(&run_dir).ok().filter(RunRecord::is_finished);
            let elapsed = job.started.elapsed().as_secs_f64();
            let line = match (&record, status.success()) {
                _ if status.code() == Some(crate::EXIT_INTERRUPTED) => {
                    entry.status = RunStatus::Pending;
                    format!("stopped {} with a checkpoint; it resumes when the sweep runs again", entry.name)
                }
                (Some(record), true) => {
                    entry.status = RunStatus::Finished;
                    trained += 1;
                    let last = record.curve.last().map_or(f64::NAN, |&(_, r)| r);
                    format!("finished {} in {elapsed:.0} s: final return {last:.1}", entry.name)
                }
                _ => {
                    let log = dir.join("logs").join(format!("{}.log", entry.name));
                    let error = last_error_line(&log).unwrap_or_else(|| format!("the training process ended with {status}"));
                    entry.status = RunStatus::Failed;
                    entry.error = Some(error.clone());
                    format!("FAILED {}: {error}", entry.name)
                }
            };
            steps_done += runs[job.index].config.steps;
            view.finish_run(&job.bar, &line);
            manifest.write(dir)?;
        }
        running = still_running;
        view.set_total(steps_done + running.iter().map(|j| j.bar.position()).sum::<u64>(), trained);
    }
    view.finish();
    Ok(trained)
}

/// Starts `d2q train` on one run's config, its output going to `logs/<run>.log` (appended to
/// when the run resumes).
fn spawn(exe: &Path, dir: &Path, run: &ManifestRun, found: Found) -> anyhow::Result<Child> {
    let log_path = dir.join("logs").join(format!("{}.log", run.name));
    let log = File::options().create(true).write(true).append(found == Found::Resumable).truncate(found != Found::Resumable).open(&log_path);
    let log = log.map_err(|e| anyhow::anyhow!("cannot create {}: {e}", log_path.display()))?;
    let mut command = Command::new(exe);
    command.arg("train").arg("--config").arg(dir.join(&run.config)).arg("--quiet");
    match found {
        Found::Resumable => command.arg("--resume").arg(dir.join(&run.run_dir)),
        // Half-written files without a checkpoint: start over.
        Found::Unfinished => command.arg("--run-dir").arg(dir.join(&run.run_dir)).arg("--force"),
        Found::Nothing | Found::Finished => command.arg("--run-dir").arg(dir.join(&run.run_dir)),
    };
    // In a process group of its own, so a Ctrl-C in the terminal reaches only the sweep, which
    // passes it on once (a second signal would end the run without a checkpoint).
    std::os::unix::process::CommandExt::process_group(&mut command, 0);
    command.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    command.spawn().map_err(|e| anyhow::anyhow!("cannot start {}: {e}", exe.display()))
}

/// Sends SIGTERM to a run, which then checkpoints after its current step and exits.
fn stop(child: &Child) {
    use nix::sys::signal::{kill, Signal};
    use nix::unistd::Pid;
    // It may have exited meanwhile; its exit status is read in the next round either way.
    let _ = kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM);
}

/// The last `error: ...` line a run printed, without the prefix.
fn last_error_line(log: &Path) -> Option<String> {
    let text = fs::read_to_string(log).ok()?;
    text.lines().rev().find_map(|l| l.strip_prefix("error: ")).map(str::to_owned)
}

/// How far a running run is, from the end of its `metrics.jsonl`.
struct Progress {
    step: u64,
    last_eval: Option<f64>,
}

/// Reads the last rows of `metrics.jsonl`: the step of the newest row and the newest evaluation.
/// The trainer flushes the file at every evaluation, so this trails by at most `eval_every`.
fn read_progress(run_dir: &Path) -> Option<Progress> {
    let mut file = File::open(run_dir.join("metrics.jsonl")).ok()?;
    let length = file.metadata().ok()?.len();
    file.seek(SeekFrom::Start(length.saturating_sub(16 * 1024))).ok()?;
    let mut tail = String::new();
    file.read_to_string(&mut tail).ok()?;
    let rows: Vec<serde_json::Value> = tail.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let step = rows.iter().filter_map(|r| r["step"].as_u64()).max()?;
    let last_eval = rows.iter().rev().find(|r| r["kind"] == "eval").and_then(|r| r["return_mean"].as_f64());
    Some(Progress { step, last_eval })
}

/// The live view: one bar per running run and one for the whole sweep (steps of all runs to
/// train, with its ETA). Hidden when stderr is not a terminal or with `--quiet`, which print one
/// line per finished run instead.
struct LiveView {
    multi: MultiProgress,
    total: ProgressBar,
    runs: usize,
}

impl LiveView {
    fn new(quiet: bool, total_steps: u64, runs: usize) -> Self {
        let target = if quiet { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() };
        let multi = MultiProgress::with_draw_target(target);
        let total = multi.add(ProgressBar::new(total_steps));
        total.set_style(
            ProgressStyle::with_template("sweep {bar:30.green/blue} {msg}  {human_pos}/{human_len} steps  {per_sec}  ETA {eta}")
                .expect("the template is valid")
                .progress_chars("=> "),
        );
        total.set_message(format!("0/{runs} runs"));
        Self { multi, total, runs }
    }

    fn add_run(&self, name: &str, steps: u64) -> ProgressBar {
        let bar = self.multi.add(ProgressBar::new(steps));
        bar.set_style(
            ProgressStyle::with_template("  {prefix:30} {bar:20.cyan/blue} {human_pos}/{human_len}  ETA {eta}  {msg}")
                .expect("the template is valid")
                .progress_chars("=> "),
        );
        bar.set_prefix(name.to_owned());
        bar
    }

    fn finish_run(&self, bar: &ProgressBar, line: &str) {
        self.multi.remove(bar);
        if self.multi.is_hidden() {
            eprintln!("{line}");
        } else {
            let _ = self.multi.println(line);
        }
    }

    fn set_total(&self, steps: u64, finished: usize) {
        self.total.set_position(steps);
        self.total.set_message(format!("{finished}/{} runs", self.runs));
    }

    fn finish(&self) {
        self.total.finish_and_clear();
    }
}
