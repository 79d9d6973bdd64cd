#!/usr/bin/env bash
# Trains Stable-Baselines3's TD3 and d2q's TD3 and D2Q on Hopper-v5 with identical settings
# (400-300 networks, batch 100, Adam 1e-3, one update per env step, 1000 random steps first,
# one torch thread) for the same number of steps, alternating, and prints env-steps/s of each
# and the ratios (of the means, and round by round against that round's SB3, which is steadier
# on a machine whose speed drifts). d2q runs twice: with float32 products (the default, as SB3) and with
# `agent.precision = "bf16"` (bfloat16 products, float32 everything else). Not part of the
# test suite.
#
#   benches/sb3_side_by_side.sh [STEPS] [ROUNDS]      (defaults: 6000 steps, 2 rounds)
#
# SB3 needs an importable torch, which the project's lean libtorch install is not, so it gets a
# bench-only venv, benches/.venv-sb3 (benches/sb3_venv.sh: full torch wheel from PyPI, ~5 GB, made once).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
steps="${1:-6000}"
rounds="${2:-2}"
"$root/setup/setup.sh"
cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p d2q-cli

sb3_python="$("$root/benches/sb3_venv.sh")"

sb3() {
  "$sb3_python" - "$steps" <<'PY'
import sys, time
import numpy as np, torch, gymnasium as gym
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise
torch.set_num_threads(1)
steps = int(sys.argv[1])
env = gym.make("Hopper-v5")
n = env.action_space.shape[0]
model = TD3("MlpPolicy", env, learning_rate=1e-3, buffer_size=1_000_000, learning_starts=1000, batch_size=100,
            tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_delay=2, target_policy_noise=0.2,
            target_noise_clip=0.5, action_noise=NormalActionNoise(np.zeros(n), 0.1 * np.ones(n)),
            policy_kwargs=dict(net_arch=[400, 300]), device="cpu", seed=0)
start = time.perf_counter()
model.learn(total_timesteps=steps)
print(f"{steps / (time.perf_counter() - start):.1f}")
PY
}

d2q() {
  local algo="$1" precision="$2" dir
  dir="$(mktemp -d)"
  local start end
  start=$(date +%s.%N)
  "$root/target/release/d2q" train --algo "$algo" --env Hopper-v5 --steps "$steps" --seed 0 --quiet --run-dir "$dir/run" \
    --set start_steps=1000 --set eval_every="$steps" --set eval_episodes=1 --set threads=1 --set agent.precision="$precision" >/dev/null 2>&1
  end=$(date +%s.%N)
  rm -rf "$dir"
  python3 -c "print(f'{$steps / ($end - $start):.1f}')"
}

trainers=(sb3 td3/f32 d2q/f32 td3/bf16 d2q/bf16)
rates=""  # "round trainer rate" lines
for round in $(seq 1 "$rounds"); do
  for who in "${trainers[@]}"; do
    if [ "$who" = sb3 ]; then rate=$(sb3); else rate=$(d2q "${who%/*}" "${who#*/}"); fi
    echo "round $round: $who $rate env-steps/s" >&2
    rates+="$round $who $rate"$'\n'
  done
done
python3 - "$rounds" "$steps" "$rates" <<'PY'
import sys
from collections import defaultdict
rounds, steps = int(sys.argv[1]), int(sys.argv[2])
rate = defaultdict(dict)  # trainer -> round -> env-steps/s
for line in sys.argv[3].split("\n"):
    if line:
        r, who, value = line.split()
        rate[who][r] = float(value)
names = [("sb3", "Stable-Baselines3 2.9.2 TD3"), ("td3/f32", "d2q td3, float32"), ("d2q/f32", "d2q d2q, float32"),
         ("td3/bf16", "d2q td3, bf16 products"), ("d2q/bf16", "d2q d2q, bf16 products")]
mean = lambda values: sum(values) / len(values)
print(f"Hopper-v5, {steps} steps, mean of {rounds} alternating rounds, one torch thread")
print("| trainer | env-steps/s | vs SB3 TD3 | vs SB3 TD3 per round (its own round's SB3) |\n| --- | --- | --- | --- |")
for who, name in names:
    per_round = [rate[who][r] / rate["sb3"][r] for r in sorted(rate[who])]
    print(f"| {name} | {mean(list(rate[who].values())):.0f} | {mean(list(rate[who].values())) / mean(list(rate['sb3'].values())):.2f}x "
          f"| {', '.join(f'{x:.2f}x' for x in per_round)} |")
PY
