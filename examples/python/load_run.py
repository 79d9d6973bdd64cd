"""Rebuilds a d2q run's actor and critics from its safetensors files with numpy alone, and checks
them against the actions and Q values that `d2q eval --steps-out` wrote for the same states.

    d2q eval runs/td3-Hopper-v5-seed0 --episodes 1 --steps-out steps.csv
    .venv/bin/python examples/python/load_run.py runs/td3-Hopper-v5-seed0 steps.csv

For TD3, D2Q and DDPG runs (a deterministic tanh actor; SAC's Gaussian actor has other names) with
the default `mlp` critic, in float32. The layout (docs/training.md):
- actor.safetensors: `hidden.<i>.weight` [out, in] and `hidden.<i>.bias` [out] per ReLU layer,
  `out.weight` [act_dim, last], `out.bias`; the action is tanh of the output, in [-1, 1]; the env
  gets `low + (a + 1) / 2 (high - low)`.
- critic.safetensors (and critic_target): the critics fused, member first: `hidden.<i>.weight`
  [members, in, out], `hidden.<i>.bias` [members, out], `out.weight` [members, last, 1],
  `out.bias` [members, 1]; the input is concat(obs, action) with the action in [-1, 1], not the
  env's box. TD3 and D2Q have two members (q1, q2), DDPG one.
"""

import csv
import json
import struct
import sys
from pathlib import Path

import numpy as np


def read_safetensors(path):
    """Every tensor of a safetensors file as a float32 numpy array (the format: an 8-byte
    little-endian header length, a JSON header of names, dtypes, shapes and byte offsets, then the
    raw data)."""
    data = Path(path).read_bytes()
    length = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + length])
    tensors = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", f"{name} is {info['dtype']}: this reader takes float32 weights"
        start, end = info["data_offsets"]
        raw = data[8 + length + start : 8 + length + end]
        tensors[name] = np.frombuffer(raw, dtype="<f4").reshape(info["shape"])
    return tensors


def actor(weights, obs):
    """pi(obs) in [-1, 1] for obs [n, obs_dim]."""
    x, i = obs, 0
    while f"hidden.{i}.weight" in weights:
        x = np.maximum(x @ weights[f"hidden.{i}.weight"].T + weights[f"hidden.{i}.bias"], 0.0)
        i += 1
    return np.tanh(x @ weights["out.weight"].T + weights["out.bias"])


def critics(weights, obs, action):
    """Every member's Q(obs, action), [members, n], for action in [-1, 1]."""
    x, i = np.concatenate([obs, action], axis=1)[None], 0
    while f"hidden.{i}.weight" in weights:
        x = np.maximum(x @ weights[f"hidden.{i}.weight"] + weights[f"hidden.{i}.bias"][:, None, :], 0.0)
        i += 1
    return (x @ weights["out.weight"] + weights["out.bias"][:, None, :])[..., 0]


def main(run_dir, steps_csv):
    run = Path(run_dir)
    with open(steps_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    columns = rows[0].keys()
    obs = np.array([[float(r[c]) for c in columns if c.startswith("obs_")] for r in rows], dtype=np.float32)
    action = np.array([[float(r[c]) for c in columns if c.startswith("action_")] for r in rows], dtype=np.float32)
    ours = {"action": actor(read_safetensors(run / "actor.safetensors"), obs)}
    q = critics(read_safetensors(run / "critic.safetensors"), obs, action)
    names = ["q1", "q2"] if q.shape[0] == 2 else ["q"]
    ours.update(zip(names, q))
    worst = 0.0
    for name, value in ours.items():
        theirs = action if name == "action" else np.array([float(r[name]) for r in rows], dtype=np.float32)
        error = float(np.max(np.abs(value.reshape(theirs.shape) - theirs) / np.maximum(1.0, np.abs(theirs))))
        print(f"{name}: largest difference from d2q {error:.2e} (relative where |value| > 1) over {len(rows)} states")
        worst = max(worst, error)
    if worst > 1e-4:
        sys.exit(f"the rebuilt networks differ from d2q's by {worst:.2e}")
    print("the rebuilt networks match d2q's actions and Q values")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: load_run.py RUN_DIR STEPS_CSV (from d2q eval RUN_DIR --steps-out STEPS_CSV)")
    main(sys.argv[1], sys.argv[2])
