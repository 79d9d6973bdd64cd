"""How much bfloat16 products bias TD3's clipped double-Q target, measured on a trained run.

    .venv/bin/python benches/bf16_target_bias.py RUN_DIR [STATES]

The hypothesis of issue 20: with `precision = "bf16"` each target critic's output carries its own
rounding noise (its hidden layers' inputs and weights rounded to bfloat16, products summed in
float32, as d2q's CPU pass does: `framework/src/nn/backprop.rs`); the two critics' noises are
nearly independent (different weights), and `min(q1', q2')` turns independent zero-mean noise into
a downward bias, which bootstrapping accumulates to about `bias * gamma / (1 - gamma)`.

This script loads RUN_DIR's target actor and target critics (a TD3 or D2Q run on a Gymnasium
MuJoCo task), collects STATES states (default 5000) by running the trained actor with its
exploration noise in the Gymnasium env of the run, builds TD3's smoothed target actions, and
prints each critic's bfloat16-minus-float32 error (mean, std), the correlation of the two errors,
the bias of `min(q1', q2')` against its float32 value (and the part of it the min adds to the
error of the critic it picks), with what bootstrapping makes of it.
"""

import json
import pathlib
import struct
import sys
import tomllib

import numpy as np


def load(path):
    """The float32 tensors of a safetensors file."""
    data = path.read_bytes()
    size = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + size])
    body = data[8 + size :]
    tensors = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", f"{path}: {name} is {info['dtype']}"
        start, end = info["data_offsets"]
        tensors[name] = np.frombuffer(body[start:end], dtype=np.float32).reshape(info["shape"])
    return tensors


def bf16(x):
    """Rounds float32 values to the nearest bfloat16 (ties to even), as d2q's `to_bf16`."""
    bits = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    rounded = (bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000
    return rounded.astype(np.uint32).view(np.float32)


def mlp(x, layers, bf16_products, tanh=False):
    """Hidden layers (ReLU) then a float32 output layer; `layers` as (W [in, out], b)."""
    h = x.astype(np.float32)
    for i, (w, b) in enumerate(layers):
        last = i == len(layers) - 1
        if bf16_products and not last:
            # bfloat16 operands: their products are exact in float32; sums in float64 here,
            # which differs from MKL's float32 sums by far less than the rounding studied.
            z = (bf16(h).astype(np.float64) @ bf16(w).astype(np.float64)).astype(np.float32) + b
        else:
            z = (h.astype(np.float64) @ w.astype(np.float64)).astype(np.float32) + b
        h = z if last else np.maximum(z, 0)
    return np.tanh(h) if tanh else h


def actor_layers(t):
    names = sorted({k.rsplit(".", 1)[0] for k in t if k.startswith("hidden.")}, key=lambda n: int(n.split(".")[1]))
    return [(t[f"{n}.weight"].T, t[f"{n}.bias"]) for n in names] + [(t["out.weight"].T, t["out.bias"])]


def critic_layers(t, member):
    names = sorted({k.rsplit(".", 1)[0] for k in t if k.startswith("hidden.")}, key=lambda n: int(n.split(".")[1]))
    return [(t[f"{n}.weight"][member], t[f"{n}.bias"][member]) for n in names] + [(t["out.weight"][member], t["out.bias"][member])]


def main(run_dir, states):
    import gymnasium as gym

    run_dir = pathlib.Path(run_dir)
    config = tomllib.loads((run_dir / "config.toml").read_text())
    agent = config.get("agent", {})
    gamma = agent.get("gamma", 0.99)
    sigma, clip, explore = agent.get("policy_noise", 0.2), agent.get("noise_clip", 0.5), agent.get("exploration_noise", 0.1)
    actor = actor_layers(load(run_dir / "actor_target.safetensors"))
    online_actor = actor_layers(load(run_dir / "actor.safetensors"))
    critics = load(run_dir / "critic_target.safetensors")
    members = critics["out.bias"].shape[0]
    assert members == 2, f"{run_dir}: {members} critics; this measures the twin critics' min"

    env = gym.make(config["env"])
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    next_obs = []
    while len(next_obs) < states:
        action = mlp(obs[None], online_actor, False, tanh=True)[0]
        action = np.clip(action + rng.normal(0, explore, action.shape), -1, 1)
        low, high = env.action_space.low, env.action_space.high
        obs, _, terminated, truncated, _ = env.step(low + (action + 1) * (high - low) / 2)
        next_obs.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
    s = np.array(next_obs, dtype=np.float32)
    noise = np.clip(rng.normal(0, sigma, (len(s), env.action_space.shape[0])), -clip, clip)

    print(f"{run_dir}: {config['algo']} on {config['env']}, {len(s)} states from its actor, gamma {gamma}")
    for what, actor_bf16 in [("float32 target actor", False), ("bfloat16 target actor", True)]:
        a = np.clip(mlp(s, actor, actor_bf16, tanh=True) + noise, -1, 1).astype(np.float32)
        x = np.concatenate([s, a], axis=1)
        exact = [mlp(x, critic_layers(critics, m), False)[:, 0].astype(np.float64) for m in range(2)]
        a32 = np.clip(mlp(s, actor, False, tanh=True) + noise, -1, 1).astype(np.float32)
        exact32 = [mlp(np.concatenate([s, a32], axis=1), critic_layers(critics, m), False)[:, 0].astype(np.float64) for m in range(2)]
        rounded = [mlp(x, critic_layers(critics, m), True)[:, 0].astype(np.float64) for m in range(2)]
        errors = [r - e for r, e in zip(rounded, exact)]
        bias = np.minimum(*rounded) - np.minimum(*exact32)
        q = np.minimum(*exact32)
        print(f"\n{what}, bfloat16 target critics:")
        print(f"  min(q1', q2') in float32: mean {q.mean():.3f}, std {q.std():.3f}")
        for m, e in enumerate(errors):
            print(f"  critic {m + 1} error: mean {e.mean():+.5f}, std {e.std():.5f}")
        print(f"  correlation of the two errors: {np.corrcoef(*errors)[0, 1]:+.3f}")
        se = bias.std() / np.sqrt(len(bias))
        print(f"  bias of min(q1', q2'): {bias.mean():+.5f} ± {se:.5f} (std err) = {bias.mean() / abs(q.mean()) * 100:+.3f}% of its mean")
        # What the min adds to the rounding error of the critic it picks in float32 (the
        # part that independent noise would make negative).
        picked = np.where(exact[0] <= exact[1], errors[0], errors[1])
        print(f"  of which the min's own part (bias minus the picked critic's error): {bias.mean() - picked.mean():+.5f}")
        print(f"  what bootstrapping makes of it (bias * gamma / (1 - gamma)): {bias.mean() * gamma / (1 - gamma):+.3f}")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) == 3 else 5000)
