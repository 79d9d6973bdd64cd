"""d2q's Ray driver: trains the runs of one sweep directory as Ray tasks, one CPU each.

`d2q sweep --backend ray` starts this script with the project venv's Python (where Ray is pinned)
and reads what it prints; it is not meant to be run by hand. Why a Python process and not Ray's
Jobs REST API or the Python interpreter d2q embeds: Ray's Python API is the client that has task
retries on worker and node death (the Jobs API leaves retries to the submitter and needs
ray[default], 720 MB), and a process of its own keeps Ray's threads, signal handlers and logging
out of d2q.

Protocol. argv[1] is a JSON object: address, sweep_dir (absolute), exe (the driver's d2q), jobs
(the most tasks at once, or null: the cluster's CPUs), retries, node_local (see below), runs (the
names to train). On stdout, one JSON object per line:
  {"event": "connected", "nodes": [...], "cpus": N}
  {"event": "started", "run": NAME}                      submitted to Ray
  {"event": "ended", "run": NAME, "outcome": "finished" | "failed" | "interrupted", "error": ...}
  {"event": "done"}                                      every run ended
  {"event": "error", "message": ...}                     the cluster could not be used or was lost
A line "stop" on stdin stops the running tasks (each passes SIGTERM to its `d2q train`, which
checkpoints) and submits no more; end of stdin (d2q gone) ends the driver, and Ray then ends its
tasks.

Each task runs `d2q sweep-run SWEEP_DIR RUN` on its node, which trains the run from scratch or
resumes it from its newest checkpoint. A training process killed by a signal (SIGKILL, the OOM
killer) or a node that dies makes Ray retry the task, and the retry resumes.

With node_local (for clusters without a shared filesystem) a task instead trains the run's config
(sent with the task) into a temp dir of its node and returns the finished run directory without
its checkpoints, which this driver writes into the sweep directory; a run stopped or retried
starts over.
"""

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time

# `d2q train`'s exit status when stopped by SIGINT/SIGTERM with a checkpoint (d2q's EXIT_INTERRUPTED).
EXIT_INTERRUPTED = 130


def emit(**event):
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def one_line(text):
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return " ".join(lines) if lines else "no message"


class RunKilled(Exception):
    """The run's training process died of a signal it was not sent by the sweep: Ray retries it."""


def this_node():
    """The node's address and its `node ADDRESS (HOST)` for messages."""
    import ray

    node = ray.util.get_node_ip_address()
    return node, f"node {node} ({socket.gethostname()})"


def find_d2q(exe, where):
    """The driver's d2q if this node has it at the same path, else d2q from PATH."""
    program = exe if os.access(exe, os.X_OK) else shutil.which("d2q")
    if program is None:
        raise NodeUnfit(
            f"{where} has no d2q executable at {exe} nor on its PATH: "
            "install the same d2q build at that path on every node (shared filesystem or one image), or put it on PATH"
        )
    return program


class NodeUnfit(Exception):
    """This node cannot train the run: the message says why and what to do."""


def run_to_end(command, log, where):
    """Runs a d2q process (output to `log`) to its end; returns "finished", "failed" or
    "interrupted". Ray's cancel stops it with SIGTERM (it checkpoints); a death by any other
    signal raises RunKilled, which Ray retries."""
    log.flush()
    child = subprocess.Popen(
        command,
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=log,
        # The run dies with this worker (it checks that its parent is this process).
        env={**os.environ, "D2Q_PARENT_PID": str(os.getpid())},
    )
    try:
        # Polled, not wait(): Ray's cancel raises KeyboardInterrupt only between Python steps.
        while child.poll() is None:
            time.sleep(0.2)
    except KeyboardInterrupt:
        child.send_signal(signal.SIGTERM)
        child.wait()
        return "interrupted"
    code = child.returncode
    if code < 0:
        raise RunKilled(f"the training process on {where} was killed by signal {-code}")
    return {0: "finished", EXIT_INTERRUPTED: "interrupted"}.get(code, "failed")


def train_one(sweep_dir, name, exe):
    """One Ray task: checks the node can see the sweep and run d2q, then trains `name` there."""
    node, where = this_node()
    try:
        if not os.path.isfile(os.path.join(sweep_dir, "sweep.json")):
            raise NodeUnfit(
                f"{where} cannot see the sweep directory {sweep_dir}: put it on a filesystem every node "
                "mounts at the same path (NFS, Lustre), or train with --node-local"
            )
        program = find_d2q(exe, where)
    except NodeUnfit as unfit:
        return {"outcome": "failed", "node": node, "error": str(unfit)}
    with open(os.path.join(sweep_dir, "logs", f"{name}.log"), "a") as log:
        # d2q reads the node of a run from this line (and counts attempts by it).
        log.write(f"d2q sweep: {name} started on {where}\n")
        return {"outcome": run_to_end([program, "sweep-run", sweep_dir, name], log, where), "node": node}


def train_node_local(name, config, exe):
    """One Ray task without a shared filesystem: trains `config` (the run's resolved config,
    as text) in a temp dir of this node; returns the log and, for a finished run, its run
    directory as a tar archive without the checkpoints."""
    node, where = this_node()
    try:
        program = find_d2q(exe, where)
    except NodeUnfit as unfit:
        return {"outcome": "failed", "node": node, "error": str(unfit)}
    work = tempfile.mkdtemp(prefix="d2q-run-")
    try:
        config_path, run_dir, log_path = (os.path.join(work, f) for f in ("config.toml", "run", "log"))
        with open(config_path, "w") as file:
            file.write(config)
        with open(log_path, "w") as log:
            log.write(f"d2q sweep: {name} started on {where}\n")
            command = [program, "train", "--config", config_path, "--run-dir", run_dir, "--quiet"]
            outcome = run_to_end(command, log, where)
        result = {"outcome": outcome, "node": node}
        with open(log_path) as log:
            result["log"] = log.read()
        if outcome == "finished":
            archive = io.BytesIO()
            with tarfile.open(fileobj=archive, mode="w") as tar:
                for entry in sorted(os.listdir(run_dir)):
                    if entry != "checkpoints":
                        tar.add(os.path.join(run_dir, entry), arcname=entry)
            result["files"] = archive.getvalue()
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)


def deliver(sweep_dir, name, result):
    """Writes what a node-local task sent back into the sweep directory: its log, and its
    finished run directory (whole or not at all: unpacked beside it, then renamed)."""
    runs = os.path.join(sweep_dir, "runs")
    with open(os.path.join(sweep_dir, "logs", f"{name}.log"), "a") as log:
        log.write(result.pop("log", ""))
    files = result.pop("files", None)
    if files is None:
        return
    incoming, target = os.path.join(runs, f".incoming-{name}"), os.path.join(runs, name)
    shutil.rmtree(incoming, ignore_errors=True)
    with tarfile.open(fileobj=io.BytesIO(files)) as tar:
        tar.extractall(incoming, filter="data")
    shutil.rmtree(target, ignore_errors=True)
    os.rename(incoming, target)


def read_commands(stop):
    """Sets `stop` on a "stop" line; ends the driver when stdin closes (d2q has gone)."""
    for line in sys.stdin:
        if line.strip() == "stop":
            stop.set()
    os._exit(1)


def main():
    request = json.loads(sys.argv[1])
    address = request["address"]
    try:
        import ray
        from ray.exceptions import RayTaskError, TaskCancelledError
    except ImportError as error:
        emit(event="error", message=f"Ray is not installed in {sys.prefix} ({error}); run ./setup/setup.sh")
        return 1
    try:
        ray.init(address=address, logging_level="ERROR", log_to_driver=False, configure_logging=True)
    except Exception as error:  # Ray raises ConnectionError, RuntimeError and others here
        emit(event="error", message=f"cannot join the Ray cluster at {address}: {one_line(error)}")
        return 1

    def cpus():
        return int(ray.cluster_resources().get("CPU", 0))

    nodes = sorted(n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"])
    emit(event="connected", nodes=nodes, cpus=cpus())

    sweep_dir, exe = request["sweep_dir"], request["exe"]
    options = dict(num_cpus=1, max_retries=request["retries"], retry_exceptions=[RunKilled])
    if request["node_local"]:
        task = ray.remote(**options)(train_node_local)

        def submit(name):
            with open(os.path.join(sweep_dir, "configs", f"{name}.toml")) as config:
                return task.remote(name, config.read(), exe)
    else:
        task = ray.remote(**options)(train_one)

        def submit(name):
            return task.remote(sweep_dir, name, exe)
    queue = list(request["runs"])
    running = {}
    stop = threading.Event()
    threading.Thread(target=read_commands, args=(stop,), daemon=True).start()
    cancelled = False
    try:
        while queue or running:
            # Without --jobs: as many as the cluster has CPUs now (nodes may join or leave).
            limit = request["jobs"] or max(1, cpus())
            while queue and len(running) < limit and not stop.is_set():
                name = queue.pop(0)
                running[submit(name)] = name
                emit(event="started", run=name)
            if not running:
                break
            if stop.is_set() and not cancelled:
                for ref in running:
                    ray.cancel(ref, force=False)
                cancelled = True
            done, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
            for ref in done:
                name = running.pop(ref)
                try:
                    result = ray.get(ref)
                except TaskCancelledError:
                    result = {"outcome": "interrupted"}  # stopped before it started
                except RayTaskError as error:
                    cause = error.cause if error.cause is not None else error
                    retried = f" (after {request['retries']} retries)" if isinstance(cause, RunKilled) else ""
                    result = {"outcome": "failed", "error": f"{one_line(cause)}{retried}"}
                except ray.exceptions.RayError as error:  # the worker or its node died, past the retries
                    result = {"outcome": "failed", "error": one_line(error)}
                if request["node_local"]:
                    try:
                        deliver(sweep_dir, name, result)
                    except OSError as error:
                        result = {"outcome": "failed", "error": f"cannot write the run {result.get('node', 'a node')} sent back into {sweep_dir}: {error}"}
                emit(event="ended", run=name, **result)
    except Exception as error:
        emit(event="error", message=f"lost the Ray cluster at {address}: {one_line(error)}")
        return 1
    emit(event="done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
