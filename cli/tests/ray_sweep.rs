//! `d2q sweep --backend ray` on a Ray cluster of two nodes on this machine: a head on 127.0.0.2
//! and a node joined to it on 127.0.0.3 (Ray rewrites 127.0.0.1, see ../shared/notes/ray.md), each
//! with its own CPU. The ray backend writes the same files as the local one; a run killed on its
//! node is retried and resumes; a killed driver is rerun without training finished runs again; a
//! cluster that goes away ends the sweep with one line; bad addresses and nodes that cannot see
//! the sweep or d2q give one-line errors; `--node-local` trains where the sweep is not seen.
//!
//! Every test talks only to 127.0.0.0/8 and stops what it started: every process of a test's
//! cluster carries `D2Q_TEST_RAY_CLUSTER=<its temp dir>` in its environment (Ray's processes
//! inherit it, and so do the runs its workers start) or holds a file of that temp dir open, and
//! that is how they are found and killed.

use std::fs;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

mod common;
use common::{assert_one_line_error, d2q, wait_for_checkpoint, wait_until};

/// D2Q on Pendulum-v1 for 300 steps, checkpointing every 100.
const TINY: &str = "algo = \"d2q\"\nenv = \"Pendulum-v1\"\nsteps = 300\nstart_steps = 100\neval_every = 100\neval_episodes = 1\nlog_every = 100\ncheckpoint_every = 100\n\n[agent]\nhidden = [16, 16]\n";

/// The sweep of every test: two seeds by two values of lambda.
const GRID: [&str; 6] = ["--seeds", "0..2", "--grid", "agent.lambda=0,2", "--quiet", "--backend"];

/// The files a run must write identically on either backend.
const RUN_FILES: [&str; 7] =
    ["eval.csv", "metrics.jsonl", "config.toml", "actor.safetensors", "critic.safetensors", "actor_target.safetensors", "critic_target.safetensors"];

/// Environment of every Ray process and of the sweeps: no usage reports, no token file in ~/.ray.
const RAY_ENV: [(&str, &str); 2] = [("RAY_USAGE_STATS_ENABLED", "0"), ("RAY_AUTH_MODE", "disabled")];

/// One cluster at a time: each takes both cores and its own ports.
fn one_cluster_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A port nothing listens on at `ip` now (outside Ray's worker port range 10002-19999).
fn free_port(ip: &str) -> u16 {
    loop {
        let port = TcpListener::bind((ip, 0)).unwrap().local_addr().unwrap().port();
        if port > 20000 {
            return port;
        }
    }
}

/// The venv's `ray` command.
fn ray() -> PathBuf {
    d2q_envs::venv::venv_dir().expect("the venv (./setup/setup.sh)").join("bin/ray")
}

/// A Ray cluster of this test: its processes, ports and temp dir.
struct Cluster {
    temp: tempfile::TempDir,
    port: u16,
}

impl Cluster {
    /// A head on 127.0.0.2 with `head_cpus` CPUs.
    fn start(head_cpus: u32) -> Self {
        // Short: Ray's socket paths under it must stay below 107 bytes.
        let temp = tempfile::Builder::new().prefix("d2qray").tempdir_in("/tmp").unwrap();
        let cluster = Self { temp, port: free_port("127.0.0.2") };
        let (dashboard, agent) = (free_port("127.0.0.2").to_string(), free_port("127.0.0.2").to_string());
        let port = cluster.port.to_string();
        let mut head = cluster.ray_start(None);
        head.args(["--head", "--node-ip-address", "127.0.0.2", "--port", &port, "--num-cpus", &head_cpus.to_string()]);
        head.args(["--include-dashboard=false", "--dashboard-port", &dashboard, "--dashboard-agent-listen-port", &agent]);
        cluster.run(head, "the head");
        cluster
    }

    /// Joins a node on `ip` with one CPU; with `hidden`, in a mount namespace of its own where
    /// an empty folder covers each of those paths (a node that does not see them).
    fn add_node(&self, ip: &str, hidden: &[&Path]) {
        let agent = free_port(ip).to_string();
        let mut node = self.ray_start(Some(hidden));
        node.args(["--address", &self.address(), "--node-ip-address", ip, "--num-cpus", "1", "--dashboard-agent-listen-port", &agent]);
        self.run(node, &format!("the node on {ip}"));
    }

    /// `ray start` with this cluster's temp dir and marker, wrapped in `unshare` for `hidden`.
    fn ray_start(&self, hidden: Option<&[&Path]>) -> Command {
        let mut command = match hidden {
            Some(paths) if !paths.is_empty() => {
                let mounts: Vec<String> = paths.iter().map(|p| format!("mount -t tmpfs none '{}'", p.display())).collect();
                let mut command = Command::new("unshare");
                command.args(["--mount", "--propagation", "private", "sh", "-c", &format!("{} && exec \"$0\" \"$@\"", mounts.join(" && "))]);
                command.arg(ray());
                // No d2q on this node's PATH either.
                command.env("PATH", "/usr/bin:/bin");
                command
            }
            _ => Command::new(ray()),
        };
        command.args(["start", "--temp-dir"]).arg(self.temp.path()).envs(RAY_ENV).env("D2Q_TEST_RAY_CLUSTER", self.temp.path());
        command
    }

    fn run(&self, mut command: Command, what: &str) {
        let out = command.stdin(Stdio::null()).output().unwrap();
        assert!(out.status.success(), "ray start of {what} failed: {}", String::from_utf8_lossy(&out.stderr));
    }

    fn address(&self) -> String {
        format!("127.0.0.2:{}", self.port)
    }

    /// The processes of this cluster, the runs its workers started included: those with the
    /// marker in their environment, and those that hold a file of its temp dir open (Ray's
    /// agents write their title over their environment).
    fn pids(&self) -> Vec<i32> {
        let marker = format!("D2Q_TEST_RAY_CLUSTER={}", self.temp.path().display());
        let mut pids = processes_whose(|_, environ| environ.split(|&b| b == 0).any(|var| var == marker.as_bytes()));
        for pid in processes_whose(|_, _| true) {
            let files = fs::read_dir(format!("/proc/{pid}/fd")).into_iter().flatten().filter_map(Result::ok);
            if !pids.contains(&pid) && files.filter_map(|fd| fs::read_link(fd.path()).ok()).any(|target| target.starts_with(self.temp.path())) {
                pids.push(pid);
            }
        }
        pids
    }

    /// The node on `ip` as a machine that crashes would lose it: its raylet and every process
    /// under it (Ray's workers, the runs they train).
    fn node_processes(&self, ip: &str) -> Vec<i32> {
        let pids = self.pids();
        let raylets = processes_whose(|cmdline, _| cmdline.contains("raylet/raylet") && cmdline.contains(&format!("--node_ip_address={ip}")));
        let raylet = *raylets.iter().find(|p| pids.contains(p)).unwrap_or_else(|| panic!("no raylet of {ip} in {pids:?}"));
        let parents: Vec<(i32, i32)> = processes_whose(|_, _| true).into_iter().filter_map(|pid| Some((pid, parent_of(pid)?))).collect();
        let mut tree = vec![raylet];
        while let Some(child) = parents.iter().find(|(pid, parent)| tree.contains(parent) && !tree.contains(pid)) {
            tree.push(child.0);
        }
        tree
    }

    /// Kills every process of the cluster and waits until they are gone.
    fn stop(&self) {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let pids = self.pids();
            if pids.is_empty() || Instant::now() > deadline {
                return;
            }
            for pid in pids {
                kill(pid);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Processes (not zombies) whose command line and environment pass `keep`.
fn processes_whose(keep: impl Fn(&str, &[u8]) -> bool) -> Vec<i32> {
    let mut pids = Vec::new();
    for entry in fs::read_dir("/proc").unwrap().filter_map(Result::ok) {
        let Some(pid) = entry.file_name().to_str().and_then(|n| n.parse::<i32>().ok()) else { continue };
        let (Ok(cmdline), Ok(environ), Ok(stat)) =
            (fs::read(entry.path().join("cmdline")), fs::read(entry.path().join("environ")), fs::read_to_string(entry.path().join("stat")))
        else {
            continue;
        };
        let zombie = stat.rsplit_once(')').is_some_and(|(_, rest)| rest.trim_start().starts_with('Z'));
        let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
        if !zombie && keep(&cmdline, &environ) {
            pids.push(pid);
        }
    }
    pids
}

/// The parent process of `pid`.
fn parent_of(pid: i32) -> Option<i32> {
    let stat = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    stat.rsplit_once(')')?.1.split_whitespace().nth(1)?.parse().ok()
}

fn kill(pid: i32) {
    let _ = Command::new("kill").args(["-9", &pid.to_string()]).stderr(Stdio::null()).status();
}

/// The `d2q sweep-run` processes of the sweep in `sweep`.
fn runs_of(sweep: &Path) -> Vec<i32> {
    let needle = format!("sweep-run {}", sweep.display());
    processes_whose(|cmdline, _| cmdline.contains(&needle))
}

/// A temp dir with the sweep file `tiny.toml` (`steps` steps).
fn sweep_folder(steps: u64) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("tiny.toml"), TINY.replace("steps = 300", &format!("steps = {steps}"))).unwrap();
    dir
}

/// `d2q sweep tiny.toml` of [`GRID`] into `out` with `backend` (and the cluster's address).
fn sweep_command(dir: &Path, out: &str, backend: &str, cluster: Option<&Cluster>) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_d2q"));
    command.arg("sweep").arg("tiny.toml").args(GRID).arg(backend).args(["--out", out]).current_dir(dir).envs(RAY_ENV).env_remove("RAY_ADDRESS");
    if let Some(cluster) = cluster {
        command.args(["--ray-address", &cluster.address()]);
    }
    command
}

/// How long a sweep of these tests may take before it counts as hung. A guard, not a speed check:
/// idle, each takes under a minute, but beside other training on a 2-core machine a 2-run sweep
/// took over three minutes.
const HANG_GUARD: Duration = Duration::from_secs(600);

/// Runs `command` to its end, killing it after [`HANG_GUARD`].
fn finish(command: &mut Command) -> Output {
    let child = command.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_at_most(child, HANG_GUARD)
}

fn wait_at_most(mut child: Child, limit: Duration) -> Output {
    let deadline = Instant::now() + limit;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("still running after {limit:?}: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    child.wait_with_output().unwrap()
}

fn assert_success(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("Traceback"), "{stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned() + &stderr
}

/// The same sweep trained by the local backend, into `local`.
fn train_locally(dir: &Path) -> PathBuf {
    assert_success(&finish(&mut sweep_command(dir, "local", "local", None)));
    dir.join("local")
}

/// Every run of the sweep `sweep` has the files of the same run in `reference`, byte for byte.
fn assert_same_runs(sweep: &Path, reference: &Path) {
    let names = ["lambda0_seed0", "lambda2_seed0", "lambda0_seed1", "lambda2_seed1"];
    for name in names {
        for file in RUN_FILES {
            let (ours, theirs) = (sweep.join("runs").join(name).join(file), reference.join("runs").join(name).join(file));
            let ours = fs::read(&ours).unwrap_or_else(|e| panic!("{}: {e}", ours.display()));
            assert!(ours == fs::read(&theirs).unwrap(), "{name}/{file} differs from the local backend's");
        }
    }
}

fn manifest(sweep: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(sweep.join("sweep.json")).unwrap()).unwrap()
}

/// How many task attempts the log of run `name` records.
fn attempts(sweep: &Path, name: &str) -> usize {
    let log = fs::read_to_string(sweep.join("logs").join(format!("{name}.log"))).unwrap();
    log.lines().filter(|l| l.starts_with(&format!("d2q sweep: {name} started on node "))).count()
}

/// A two-node cluster training the sweep of `steps`-step runs into `sw`, the sweep still running.
fn sweep_on_two_nodes(steps: u64) -> (Cluster, tempfile::TempDir, Child) {
    let cluster = Cluster::start(1);
    cluster.add_node("127.0.0.3", &[]);
    let dir = sweep_folder(steps);
    let sweep = sweep_command(dir.path(), "sw", "ray", Some(&cluster)).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    (cluster, dir, sweep)
}

/// Asserts the sweep finished every run, and that Ray ran run `name` twice, the second time
/// resuming it from a checkpoint, to the local backend's files.
fn assert_retried_and_resumed(sweep: Child, dir: &Path, name: &str) {
    let printed = assert_success(&wait_at_most(sweep, HANG_GUARD));
    assert!(printed.contains("4 runs: 4 trained now, 0 already finished, 0 failed"), "{printed}");
    let sweep_dir = dir.join("sw");
    assert_eq!(attempts(&sweep_dir, name), 2, "Ray ran the task again");
    let log = fs::read_to_string(sweep_dir.join("logs").join(format!("{name}.log"))).unwrap();
    let run_dir = sweep_dir.join("runs").join(name).canonicalize().unwrap();
    assert!(log.contains(&format!("resuming {} at step ", run_dir.display())), "the retry resumed: {log}");
    assert_same_runs(&sweep_dir, &train_locally(dir));
}

#[test]
fn the_ray_backend_writes_what_the_local_backend_writes() {
    let _one = one_cluster_at_a_time();
    let cluster = Cluster::start(1);
    cluster.add_node("127.0.0.3", &[]);
    let dir = sweep_folder(300);
    let printed = assert_success(&finish(&mut sweep_command(dir.path(), "sw", "ray", Some(&cluster))));
    assert!(printed.contains("2 nodes (127.0.0.2, 127.0.0.3), 2 CPUs"), "{printed}");
    assert!(printed.contains("4 runs: 4 trained now, 0 already finished, 0 failed"), "{printed}");
    let sweep = dir.path().join("sw");
    assert_same_runs(&sweep, &train_locally(dir.path()));

    // sweep.json says which node trained what; both nodes took runs (the head's one CPU is busy
    // with the first, so Ray sends the second to the other node).
    let manifest = manifest(&sweep);
    let nodes: Vec<&str> = manifest["runs"].as_array().unwrap().iter().map(|r| r["node"].as_str().expect("a node for every run")).collect();
    assert!(nodes.iter().all(|n| n.starts_with("127.0.0.2 (") || n.starts_with("127.0.0.3 (")), "{nodes:?}");
    assert!(nodes.iter().any(|n| n.starts_with("127.0.0.3")) && nodes.iter().any(|n| n.starts_with("127.0.0.2")), "{nodes:?}");
    assert!(manifest["runs"].as_array().unwrap().iter().all(|r| r["status"] == "finished"), "{manifest}");

    // The same table from either directory, and the same command again trains nothing.
    let report = |folder: &str| assert_success(&d2q(&["report", folder], dir.path()));
    assert_eq!(report("sw"), report("local"));
    let printed = assert_success(&finish(&mut sweep_command(dir.path(), "sw", "ray", Some(&cluster))));
    assert!(printed.contains("4 runs: 0 trained now, 4 already finished, 0 failed"), "{printed}");
    assert!(cluster.pids().len() > 3, "the cluster is still up");
}

#[test]
fn a_run_killed_on_its_node_is_retried_and_resumes_to_the_same_files() {
    let _one = one_cluster_at_a_time();
    let (_cluster, dir, mut sweep) = sweep_on_two_nodes(1000);
    let sweep_dir = dir.path().join("sw");
    wait_for_checkpoint(&sweep_dir.join("runs/lambda2_seed0"), 200, &mut sweep);
    let needle = format!("sweep-run {} lambda2_seed0", sweep_dir.canonicalize().unwrap().display());
    let run = processes_whose(|cmdline, _| cmdline.contains(&needle));
    assert_eq!(run.len(), 1, "one training process of lambda2_seed0");
    kill(run[0]); // SIGKILL of its `d2q train`
    assert_retried_and_resumed(sweep, dir.path(), "lambda2_seed0");
}

#[test]
fn a_run_on_a_node_that_dies_is_retried_on_the_other_node_and_resumes() {
    let _one = one_cluster_at_a_time();
    let (cluster, dir, mut sweep) = sweep_on_two_nodes(1000);
    let sweep_dir = dir.path().join("sw");
    // One of the first two runs trains on 127.0.0.3; that node dies once the run has a
    // checkpoint.
    let on_node = |name: &str| fs::read_to_string(sweep_dir.join("logs").join(format!("{name}.log"))).is_ok_and(|l| l.contains("started on node 127.0.0.3"));
    let name = wait_until(&mut sweep, "a run on 127.0.0.3", 120, || ["lambda0_seed0", "lambda2_seed0"].into_iter().find(|n| on_node(n)));
    wait_for_checkpoint(&sweep_dir.join("runs").join(name), 200, &mut sweep);
    let node = cluster.node_processes("127.0.0.3");
    assert!(node.len() >= 3, "the raylet, a worker and its run: {node:?}");
    for pid in node {
        kill(pid);
    }
    assert_retried_and_resumed(sweep, dir.path(), name);
    let nodes: Vec<String> = manifest(&sweep_dir)["runs"].as_array().unwrap().iter().map(|r| r["node"].as_str().unwrap().to_owned()).collect();
    assert!(nodes.iter().all(|n| n.starts_with("127.0.0.2")), "every run ends on the head: {nodes:?}");
}

#[test]
fn a_killed_driver_is_rerun_and_trains_no_finished_run_again() {
    let _one = one_cluster_at_a_time();
    let (cluster, dir, mut sweep) = sweep_on_two_nodes(1000);
    let sweep_dir = dir.path().join("sw");
    // Killed once a run has finished and others train.
    let finished = wait_until(&mut sweep, "a finished run", 120, || {
        let manifest: serde_json::Value = serde_json::from_str(&fs::read_to_string(sweep_dir.join("sweep.json")).ok()?).ok()?;
        manifest["runs"].as_array()?.iter().find(|r| r["status"] == "finished").map(|r| r["name"].as_str().unwrap().to_owned())
    });
    let finished = finished.as_str();
    sweep.kill().unwrap();
    sweep.wait().unwrap();
    // Ray ends the tasks of a driver that is gone, and their runs with them.
    let deadline = Instant::now() + Duration::from_secs(30);
    while !runs_of(&sweep_dir.canonicalize().unwrap()).is_empty() {
        assert!(Instant::now() < deadline, "runs still training 30 s after their sweep was killed");
        std::thread::sleep(Duration::from_millis(100));
    }
    let before = common::snapshot(&sweep_dir.join("runs").join(finished));

    let printed = assert_success(&finish(&mut sweep_command(dir.path(), "sw", "ray", Some(&cluster))));
    assert!(printed.contains(" already finished, 0 failed"), "{printed}");
    assert!(!printed.contains(&format!("finished {finished} ")), "{finished} was not trained again: {printed}");
    assert_eq!(attempts(&sweep_dir, finished), 1);
    assert!(common::snapshot(&sweep_dir.join("runs").join(finished)) == before, "{finished} unchanged");
    assert_same_runs(&sweep_dir, &train_locally(dir.path()));
}

#[test]
fn a_cluster_that_goes_away_ends_the_sweep_with_one_line_and_keeps_finished_runs() {
    let _one = one_cluster_at_a_time();
    let cluster = Cluster::start(1);
    let dir = sweep_folder(1000);
    let mut command = sweep_command(dir.path(), "sw", "ray", Some(&cluster));
    // Ray's driver gives up on a lost head after this (60 s by default).
    command.env("RAY_gcs_rpc_server_reconnect_timeout_s", "5");
    let mut sweep = command.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let sweep_dir = dir.path().join("sw");
    let checkpoint = sweep_dir.join("runs/lambda2_seed0/checkpoints/step-000000000100.ckpt");
    wait_until(&mut sweep, "the second run's first checkpoint", 120, || checkpoint.exists().then_some(()));
    let finished = common::snapshot(&sweep_dir.join("runs/lambda0_seed0"));
    cluster.stop();
    let out = wait_at_most(sweep, Duration::from_secs(120));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let last = stderr.lines().last().unwrap();
    assert!(last.starts_with("error: lost the Ray cluster at 127.0.0.2:") && last.contains("1 of 4 runs finished"), "{stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("Traceback"), "{stderr}");
    let runs = manifest(&sweep_dir)["runs"].as_array().unwrap().clone();
    assert_eq!(runs[0]["status"], "finished");
    assert!(runs[1..].iter().all(|r| r["status"] == "pending"), "{runs:?}");
    assert!(common::snapshot(&sweep_dir.join("runs/lambda0_seed0")) == finished, "the finished run is kept as it was");
}

#[test]
fn a_node_without_the_sweep_directory_or_d2q_fails_its_runs_with_one_line_each() {
    let can_unshare = Command::new("unshare").args(["--mount", "--propagation", "private", "true"]).status().is_ok_and(|s| s.success());
    assert!(can_unshare, "this test needs `unshare --mount` (util-linux, as root) to hide folders from one Ray node");
    let _one = one_cluster_at_a_time();
    let dir = sweep_folder(300);
    let sweep_dir = dir.path().canonicalize().unwrap().join("sw");

    // Every CPU is on a node that cannot see the sweep directory.
    let cluster = Cluster::start(0);
    cluster.add_node("127.0.0.3", &[dir.path()]);
    assert_every_run_fails(
        &finish(&mut sweep_command(dir.path(), "sw", "ray", Some(&cluster))),
        &sweep_dir,
        &format!("cannot see the sweep directory {}", sweep_dir.display()),
    );
    // --node-local is for such clusters: the node trains in its own temp dir and sends the
    // finished runs back, the same files as the local backend's.
    let printed = assert_success(&finish(sweep_command(dir.path(), "sw", "ray", Some(&cluster)).arg("--node-local")));
    assert!(printed.contains("4 runs: 4 trained now, 0 already finished, 0 failed"), "{printed}");
    assert_same_runs(&sweep_dir, &train_locally(dir.path()));
    assert!(!sweep_dir.join("runs/lambda0_seed0/checkpoints").exists(), "checkpoints stay on the node");
    let log = fs::read_to_string(sweep_dir.join("logs/lambda0_seed0.log")).unwrap();
    assert!(log.contains("d2q sweep: lambda0_seed0 started on node 127.0.0.3 (") && log.contains("final evaluation at step 300"), "{log}");
    drop(cluster);

    // A node that sees the sweep but has no d2q (not at the driver's path, none on its PATH).
    let cluster = Cluster::start(0);
    cluster.add_node("127.0.0.3", &[&exe_folder()]);
    let out = finish(sweep_command(dir.path(), "sw2", "ray", Some(&cluster)).arg("--node-local"));
    assert_every_run_fails(&out, &dir.path().canonicalize().unwrap().join("sw2"), "has no d2q executable at");
}

/// Asserts a sweep whose four runs each failed with `needle` (and a node named), the sweep
/// having gone on after the first: exit code 1, one FAILED line per run, the error last.
fn assert_every_run_fails(out: &Output, sweep_dir: &Path, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("Traceback"), "{stderr}");
    let failed: Vec<&str> = stderr.lines().filter(|l| l.starts_with("FAILED ")).collect();
    assert_eq!(failed.len(), 4, "each run fails on its own, and the sweep goes on with the others: {stderr}");
    assert!(failed.iter().all(|l| l.contains("node 127.0.0.3 (") && l.contains(needle)), "{stderr}");
    let last = stderr.lines().last().unwrap();
    assert!(last.starts_with("error: 4 of 4 runs failed") && last.contains(needle), "{stderr}");
    let manifest = manifest(sweep_dir);
    assert!(manifest["runs"].as_array().unwrap().iter().all(|r| r["status"] == "failed" && r["error"].as_str().unwrap().contains(needle)), "{manifest}");
}

/// The folder of the d2q executable under test.
fn exe_folder() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_d2q")).parent().unwrap().to_owned()
}

#[test]
fn no_cluster_gives_one_line_and_writes_nothing() {
    let dir = sweep_folder(300);
    let run = |extra: &[&str]| {
        let mut command = sweep_command(dir.path(), "sw", "ray", None);
        finish(command.args(extra))
    };
    assert_one_line_error(&run(&[]), &["--backend ray needs a Ray cluster", "--ray-address", "RAY_ADDRESS", "ray start --head"]);
    let port = free_port("127.0.0.2");
    let address = format!("127.0.0.2:{port}");
    assert_one_line_error(&run(&["--ray-address", &address]), &[&format!("no Ray cluster answers at {address}"), "ray start --head"]);
    let mut with_variable = sweep_command(dir.path(), "sw", "ray", None);
    assert_one_line_error(&finish(with_variable.env("RAY_ADDRESS", &address)), &[&format!("no Ray cluster answers at {address}")]);
    assert_one_line_error(&run(&["--ray-address", "127.0.0.2"]), &["--ray-address 127.0.0.2", "HOST:PORT"]);
    let mut local = sweep_command(dir.path(), "sw", "local", None);
    assert_one_line_error(&finish(local.args(["--ray-address", &address])), &["--ray-address is for --backend ray"]);
    let mut local = sweep_command(dir.path(), "sw", "local", None);
    assert_one_line_error(&finish(local.arg("--node-local")), &["--node-local is for --backend ray"]);
    assert!(!dir.path().join("sw").exists(), "nothing written");
}
