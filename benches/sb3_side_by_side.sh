#!/usr/bin/env bash
# Trains Stable-Baselines3's TD3 and d2q's TD3 and D2Q on Hopper-v5 with identical settings
# (400-300 networks, batch 100, Adam 1e-3, one update per env step, 1000 random steps first,
# one torch thread) for the same number of steps, alternating, and prints env-steps/s of each
# and the ratios (of the means, and round by round against that round's SB3, which is steadier
# on a machine whose speed drifts); then SB3's SAC against d2q's SAC the same way (both with SB3's
# SAC defaults: 256-256, batch 256, Adam 3e-4, learned entropy coefficient). d2q runs twice: with
# float32 products (the default, as SB3) and with `agent.precision = "bf16"` (bfloat16 products,
# float32 everything else). Not part of the test suite.
#
#   benches/sb3_side_by_side.sh [STEPS] [ROUNDS] [WHICH]   (defaults: 6000 steps, 2 rounds, all)
#
# WHICH is `td3` (SB3's TD3 against d2q's TD3 and D2Q), `sac` (SB3's SAC against d2q's SAC) or `all`.
#
# SB3 needs an importable torch, which the project's lean libtorch install is not, so it gets a
# bench-only venv, benches/.venv-sb3 (benches/sb3_venv.sh: full torch wheel from PyPI, ~5 GB, made once).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
steps="${1:-6000}"
rounds="${2:-2}"
which="${3:-all}"
"$root/setup/setup.sh"
# From the root: cargo reads .cargo/config.toml (the venv's libtorch) from the working directory.
(cd "$root" && cargo build --release --quiet -p d2q-cli)

sb3_python="$("$root/benches/sb3_venv.sh")"

sb3() {
  "$sb3_python" - "$steps" "$1" <<'PY'
import sys, time
import numpy as np, torch, gymnasium as gym
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise
torch.set_num_threads(1)
steps = int(sys.argv[1])
env = gym.make("Hopper-v5")
n = env.action_space.shape[0]
if sys.argv[2] == "sac":
    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=1000, batch_size=256, tau=0.005,
                gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto", policy_kwargs=dict(net_arch=[256, 256]), device="cpu", seed=0)
else:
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

case "$which" in
  td3) trainers=(sb3 td3/f32 d2q/f32 td3/bf16 d2q/bf16) ;;
  sac) trainers=(sb3-sac sac/f32 sac/bf16) ;;
  all) trainers=(sb3 td3/f32 d2q/f32 td3/bf16 d2q/bf16 sb3-sac sac/f32 sac/bf16) ;;
  *) echo "error: WHICH is td3, sac or all, not \`$which\`" >&2; exit 2 ;;
esac
rates=""  # "round trainer rate" lines
for round in $(seq 1 "$rounds"); do
  for who in "${trainers[@]}"; do
    case "$who" in
      sb3) rate=$(sb3 td3) ;;
      sb3-sac) rate=$(sb3 sac) ;;
      *) rate=$(d2q "${who%/*}" "${who#*/}") ;;
    esac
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
names = [("sb3", "Stable-Baselines3 2.9.2 TD3", "sb3"), ("td3/f32", "d2q td3, float32", "sb3"), ("d2q/f32", "d2q d2q, float32", "sb3"),
         ("td3/bf16", "d2q td3, bf16 products", "sb3"), ("d2q/bf16", "d2q d2q, bf16 products", "sb3"),
         ("sb3-sac", "Stable-Baselines3 2.9.2 SAC", "sb3-sac"), ("sac/f32", "d2q sac, float32", "sb3-sac"),
         ("sac/bf16", "d2q sac, bf16 products", "sb3-sac")]
mean = lambda values: sum(values) / len(values)
print(f"Hopper-v5, {steps} steps, mean of {rounds} alternating rounds, one torch thread")
print("| trainer | env-steps/s | vs SB3 (same algorithm) | vs SB3 per round (its own round's SB3) |\n| --- | --- | --- | --- |")
for who, name, base in names:
    if who not in rate:
        continue
    per_round = [rate[who][r] / rate[base][r] for r in sorted(rate[who])]
    print(f"| {name} | {mean(list(rate[who].values())):.0f} | {mean(list(rate[who].values())) / mean(list(rate[base].values())):.2f}x "
          f"| {', '.join(f'{x:.2f}x' for x in per_round)} |")
PY
