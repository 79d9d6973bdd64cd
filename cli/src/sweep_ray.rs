//! `d2q sweep --backend ray`: every run of the sweep as a Ray task with one CPU, on a cluster.
//!
//! d2q does not schedule: a small Python driver (`ray_driver.py`, run with the venv's Python,
//! where Ray is pinned) submits one task per run, at most `--jobs` at a time, and reports each
//! run's end on its stdout. Each task runs `d2q sweep-run SWEEP_DIR RUN` on its node, which
//! trains the run or resumes it from its newest checkpoint; Ray retries a task whose training
//! process was killed or whose node died, and the retry resumes. The sweep directory is the only
//! state, as with the local backend, so it must be on a filesystem every node sees; the live
//! view reads the run directories, and the node of each run comes from the line its task writes
//! at the top of the run's log. With `--node-local` (no shared filesystem) a task trains the run's
//! config in its node's temp dir instead and returns the finished run directory, which the driver
//! writes into the sweep directory.

use std::io::{BufRead, BufReader, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use indicatif::ProgressBar;
use serde::Deserialize;

use crate::manifest::{Manifest, RunStatus};
use crate::sweep::{conclude, show_progress, Ended, LiveView, Pool};
use crate::sweep_plan::PlannedRun;

/// The driver script, run with `python -c`.
const DRIVER: &str = include_str!("ray_driver.py");

/// How often Ray runs a task again whose training process was killed or whose node died.
pub const TASK_RETRIES: u32 = 3;

/// Where the sweep's Ray cluster is and how d2q talks to it.
#[derive(Debug)]
pub struct Cluster {
    /// `HOST:PORT` of the head node's GCS (what `ray start --head` prints), or another address
    /// `ray.init` takes.
    address: String,
    /// The venv's Python, which has Ray.
    python: PathBuf,
    /// Runs train in their nodes' temp dirs and come back finished (`--node-local`).
    node_local: bool,
}

impl Cluster {
    /// The cluster named by `--ray-address`, else by `RAY_ADDRESS`, as Ray's own tools find it;
    /// checks that something answers there and that the venv has Python (and Ray, once started).
    /// `node_local`: see `--node-local`.
    pub fn find(flag: Option<&str>, node_local: bool) -> anyhow::Result<Self> {
        let address = match flag {
            Some(address) => address.to_owned(),
            None => match std::env::var("RAY_ADDRESS") {
                Ok(address) if !address.trim().is_empty() => address.trim().to_owned(),
                _ => anyhow::bail!(
                    "--backend ray needs a Ray cluster: give --ray-address HOST:PORT or set RAY_ADDRESS; start one with `.venv/bin/ray start --head --port 6379` (then `ray start --address HEAD:6379` on the other machines)"
                ),
            },
        };
        check_listening(&address)?;
        let venv = d2q_envs::venv::venv_dir().ok_or_else(|| anyhow::anyhow!("no Python venv known for Ray; run ./setup/setup.sh or set D2Q_VENV"))?;
        let python = venv.join("bin/python");
        anyhow::ensure!(python.is_file(), "no Python at {} for Ray; run ./setup/setup.sh or set D2Q_VENV to the project's venv", python.display());
        Ok(Self { address, python, node_local })
    }
}

/// Fails at once, with what to do, where nothing listens at a `HOST:PORT` address (Ray itself
/// retries for a minute before it says so). Other forms (`auto`, `ray://`) go to Ray as given.
fn check_listening(address: &str) -> anyhow::Result<()> {
    let Some((host, port)) = address.rsplit_once(':') else {
        anyhow::ensure!(address == "auto", "--ray-address {address}: give HOST:PORT, the address `ray start --head` printed (for example 10.0.0.1:6379)");
        return Ok(());
    };
    if host.contains("://") {
        return Ok(());
    }
    let port: u16 = port.parse().map_err(|_| anyhow::anyhow!("--ray-address {address}: `{port}` is not a port; give HOST:PORT, for example 10.0.0.1:6379"))?;
    let targets: Vec<_> = (host, port)
        .to_socket_addrs()
        .map_err(|e| anyhow::anyhow!("Ray cluster address {address}: cannot resolve `{host}` ({e}); give HOST:PORT of the head node"))?
        .collect();
    let mut last = None;
    for target in &targets {
        match TcpStream::connect_timeout(target, Duration::from_secs(3)) {
            Ok(_) => return Ok(()),
            Err(e) => last = Some(e),
        }
    }
    anyhow::bail!(
        "no Ray cluster answers at {address} ({}): start one there with `.venv/bin/ray start --head --node-ip-address {host} --port {port}`, or give the address of a running one",
        last.map_or_else(|| "no address found".to_owned(), |e| e.to_string())
    )
}

/// What the driver prints, one JSON object per line.
#[derive(Debug, Deserialize)]
#[serde(tag = "event", rename_all = "lowercase")]
enum Event {
    /// Joined the cluster.
    Connected { nodes: Vec<String>, cpus: u64 },
    /// A run's task was submitted.
    Started { run: String },
    /// A run's task ended.
    Ended {
        run: String,
        outcome: String,
        #[serde(default)]
        error: Option<String>,
    },
    /// Every run ended.
    Done,
    /// The cluster could not be used, or was lost.
    Error { message: String },
}

/// A run whose task is submitted.
struct Submitted {
    index: usize,
    bar: ProgressBar,
    started: Instant,
}

/// Trains the runs `to_train` as Ray tasks on `cluster`; returns how many finished. Like the
/// local backend it keeps `manifest` current, shows a live view, and on Ctrl-C stops the runs
/// with checkpoints.
pub(crate) fn train_on_ray(
    dir: &Path,
    runs: &[PlannedRun],
    to_train: &[usize],
    manifest: &mut Manifest,
    cluster: &Cluster,
    pool: &Pool<'_>,
) -> anyhow::Result<usize> {
    let (mut driver, mut stdin, events) = start_driver(dir, runs, to_train, cluster, pool.jobs)?;
    let view = LiveView::new(pool.quiet, to_train.iter().map(|&i| runs[i].config.steps).sum(), to_train.len());
    let mut submitted: Vec<Submitted> = Vec::new();
    let (mut steps_done, mut trained, mut stop_sent, mut connected) = (0u64, 0usize, false, false);
    let outcome = loop {
        if pool.interrupt.load(Ordering::SeqCst) && !stop_sent {
            // The driver cancels the tasks; each passes SIGTERM to its run, which checkpoints.
            let _ = writeln!(stdin, "stop");
            stop_sent = true;
        }
        let event = match events.recv_timeout(Duration::from_millis(250)) {
            Ok(event) => event,
            Err(RecvTimeoutError::Timeout) => {
                for run in &submitted {
                    let entry = &mut manifest.runs[run.index];
                    if let Some(node) = node_of(dir, &entry.name) {
                        if entry.node.as_deref() != Some(node.as_str()) {
                            entry.node = Some(node);
                            manifest.write(dir)?;
                        }
                    }
                    let entry = &manifest.runs[run.index];
                    show_progress(&run.bar, &dir.join(&entry.run_dir), entry.node.as_deref());
                }
                view.set_total(steps_done + submitted.iter().map(|r| r.bar.position()).sum::<u64>(), trained);
                continue;
            }
            Err(RecvTimeoutError::Disconnected) => break Err(None),
        };
        match event {
            Event::Connected { nodes, cpus } => {
                connected = true;
                let plural = |n: u64, word: &str| format!("{n} {word}{}", if n == 1 { "" } else { "s" });
                let line =
                    format!("Ray cluster at {}: {} ({}), {}", cluster.address, plural(nodes.len() as u64, "node"), nodes.join(", "), plural(cpus, "CPU"));
                view.println(&line);
            }
            Event::Started { run } => {
                let index = index_of(manifest, &run)?;
                manifest.runs[index].status = RunStatus::Running;
                manifest.write(dir)?;
                submitted.push(Submitted { index, bar: view.add_run(&run, runs[index].config.steps), started: Instant::now() });
            }
            Event::Ended { run, outcome, error } => {
                let index = index_of(manifest, &run)?;
                let Some(position) = submitted.iter().position(|s| s.index == index) else { continue };
                let job = submitted.swap_remove(position);
                let entry = &mut manifest.runs[index];
                entry.node = node_of(dir, &entry.name).or(entry.node.take());
                let ended = match (outcome.as_str(), error) {
                    // The task's own reason (a node without the sweep directory or d2q, a run
                    // killed more often than Ray retries).
                    (_, Some(error)) => Ended::Refused(error),
                    ("finished", None) => Ended::Finished,
                    ("interrupted", None) => Ended::Interrupted,
                    (_, None) => Ended::Failed("the training process failed".into()),
                };
                let line = conclude(dir, entry, ended, job.started.elapsed().as_secs_f64());
                trained += usize::from(entry.status == RunStatus::Finished);
                steps_done += runs[index].config.steps;
                view.finish_run(&job.bar, &line);
                manifest.write(dir)?;
            }
            Event::Done => break Ok(()),
            Event::Error { message } => break Err(Some(message)),
        }
    };
    view.finish();
    drop(stdin);
    let status = driver.wait();
    if let Err(message) = outcome {
        // Runs the cluster took with it have checkpoints: the next sweep resumes them.
        for run in &submitted {
            manifest.runs[run.index].status = RunStatus::Pending;
        }
        manifest.write(dir)?;
        let message = message.unwrap_or_else(|| {
            format!(
                "lost the Ray cluster at {}: its driver ended ({}; see {})",
                cluster.address,
                status.map_or_else(|e| e.to_string(), |s| s.to_string()),
                driver_log(dir).display()
            )
        });
        if !connected {
            anyhow::bail!("{message}");
        }
        let finished = manifest.runs.iter().filter(|r| r.status == RunStatus::Finished).count();
        anyhow::bail!(
            "{message}; {finished} of {} runs finished, kept in {}; run the same command again once the cluster is back (or with another --ray-address) to train the rest",
            manifest.runs.len(),
            dir.display()
        );
    }
    Ok(trained)
}

/// Starts the driver on the runs to train; returns it, its stdin (for "stop") and its events.
fn start_driver(
    dir: &Path,
    runs: &[PlannedRun],
    to_train: &[usize],
    cluster: &Cluster,
    jobs: Option<usize>,
) -> anyhow::Result<(Child, ChildStdin, Receiver<Event>)> {
    let sweep_dir = dir.canonicalize().map_err(|e| anyhow::anyhow!("cannot resolve {}: {e}", dir.display()))?;
    let exe = std::env::current_exe().map_err(|e| anyhow::anyhow!("cannot find the d2q executable for the Ray tasks: {e}"))?;
    let request = serde_json::json!({
        "address": cluster.address,
        "sweep_dir": sweep_dir,
        "exe": exe,
        "jobs": jobs,
        "retries": TASK_RETRIES,
        "node_local": cluster.node_local,
        "runs": to_train.iter().map(|&i| &runs[i].name).collect::<Vec<_>>(),
    });
    let log_path = driver_log(dir);
    let log = std::fs::File::options().create(true).append(true).open(&log_path).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", log_path.display()))?;
    let mut command = Command::new(&cluster.python);
    command.arg("-c").arg(DRIVER).arg(request.to_string()).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(log);
    // In a process group of its own: a Ctrl-C in the terminal reaches only d2q, which stops the
    // runs through the driver.
    std::os::unix::process::CommandExt::process_group(&mut command, 0);
    let mut driver = command.spawn().map_err(|e| anyhow::anyhow!("cannot start the Ray driver with {}: {e}", cluster.python.display()))?;
    let stdin = driver.stdin.take().expect("stdin is piped");
    let stdout = driver.stdout.take().expect("stdout is piped");
    let (sender, events) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            // Anything else on stdout (a stray print of Ray's) is not an event.
            if let Ok(event) = serde_json::from_str::<Event>(&line) {
                if sender.send(event).is_err() {
                    break;
                }
            }
        }
    });
    Ok((driver, stdin, events))
}

/// The driver's own log (Ray's warnings and errors).
fn driver_log(dir: &Path) -> PathBuf {
    dir.join("logs").join("ray-driver.log")
}

/// The manifest index of run `name`.
fn index_of(manifest: &Manifest, name: &str) -> anyhow::Result<usize> {
    manifest.runs.iter().position(|r| r.name == name).ok_or_else(|| anyhow::anyhow!("the Ray driver reported run `{name}`, which this sweep does not have"))
}

/// The node of the newest task attempt of run `name`, from the line the task writes at the top
/// of its part of the run's log: `d2q sweep: NAME started on node ADDRESS (HOST)`.
fn node_of(dir: &Path, name: &str) -> Option<String> {
    let log = std::fs::read_to_string(dir.join("logs").join(format!("{name}.log"))).ok()?;
    let prefix = format!("d2q sweep: {name} started on node ");
    log.lines().rev().find_map(|line| line.strip_prefix(&prefix)).map(str::to_owned)
}
