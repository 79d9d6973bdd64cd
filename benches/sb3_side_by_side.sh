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
#   benches/sb3_side_by_side.sh [STEPS] [ROUNDS] [WHICH] [THREADS]
#   (defaults: 6000 steps, 2 rounds, all, 1)
#
# WHICH is `td3` (SB3's TD3 against d2q's TD3 and D2Q), `f32` (the same in float32 only), `sac`
# (SB3's SAC against d2q's SAC) or `all`.
# THREADS is a list of thread counts, for example "1 2": every trainer runs at each (SB3 with
# `torch.set_num_threads(N)`, d2q with `threads = N`), and each is compared with SB3 at the same count.
#
# SB3 needs an importable torch, which the project's lean libtorch install is not, so it gets a
# bench-only venv, benches/.venv-sb3 (benches/sb3_venv.sh: full torch wheel from PyPI, ~5 GB, made once).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
steps="${1:-6000}"
rounds="${2:-2}"
which="${3:-all}"
thread_counts="${4:-1}"
"$root/setup/setup.sh"
# From the root: cargo reads .cargo/config.toml (the venv's libtorch) from the working directory.
(cd "$root" && cargo build --release --quiet -p d2q-cli)

sb3_python="$("$root/benches/sb3_venv.sh")"

sb3() {
  "$sb3_python" - "$steps" "$1" "$2" <<'PY'
import sys, time
import numpy as np, torch, gymnasium as gym
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise
torch.set_num_threads(int(sys.argv[3]))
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
  local algo="$1" precision="$2" threads="$3" dir
  dir="$(mktemp -d)"
  local start end
  start=$(date +%s.%N)
  "$root/target/release/d2q" train --algo "$algo" --env Hopper-v5 --steps "$steps" --seed 0 --quiet --run-dir "$dir/run" \
    --set start_steps=1000 --set eval_every="$steps" --set eval_episodes=1 --set threads="$threads" --set agent.precision="$precision" >/dev/null 2>&1
  end=$(date +%s.%N)
  rm -rf "$dir"
  python3 -c "print(f'{$steps / ($end - $start):.1f}')"
}

case "$which" in
  td3) trainers=(sb3 td3/f32 d2q/f32 td3/bf16 d2q/bf16) ;;
  f32) trainers=(sb3 td3/f32 d2q/f32) ;;
  sac) trainers=(sb3-sac sac/f32 sac/bf16) ;;
  all) trainers=(sb3 td3/f32 d2q/f32 td3/bf16 d2q/bf16 sb3-sac sac/f32 sac/bf16) ;;
  *) echo "error: WHICH is td3, f32, sac or all, not \`$which\`" >&2; exit 2 ;;
esac
rates=""  # "round trainer threads rate" lines
for round in $(seq 1 "$rounds"); do
  for threads in $thread_counts; do
    for who in "${trainers[@]}"; do
      case "$who" in
        sb3) rate=$(sb3 td3 "$threads") ;;
        sb3-sac) rate=$(sb3 sac "$threads") ;;
        *) rate=$(d2q "${who%/*}" "${who#*/}" "$threads") ;;
      esac
      echo "round $round: $who, $threads thread(s): $rate env-steps/s" >&2
      rates+="$round $who $threads $rate"$'\n'
    done
  done
done
python3 - "$rounds" "$steps" "$rates" <<'PY'
import sys
from collections import defaultdict
rounds, steps = int(sys.argv[1]), int(sys.argv[2])
rate = defaultdict(dict)  # (trainer, threads) -> round -> env-steps/s
for line in sys.argv[3].split("\n"):
    if line:
        r, who, threads, value = line.split()
        rate[(who, int(threads))][r] = float(value)
names = [("sb3", "Stable-Baselines3 2.9.2 TD3", "sb3"), ("td3/f32", "d2q td3, float32", "sb3"), ("d2q/f32", "d2q d2q, float32", "sb3"),
         ("td3/bf16", "d2q td3, bf16 products", "sb3"), ("d2q/bf16", "d2q d2q, bf16 products", "sb3"),
         ("sb3-sac", "Stable-Baselines3 2.9.2 SAC", "sb3-sac"), ("sac/f32", "d2q sac, float32", "sb3-sac"),
         ("sac/bf16", "d2q sac, bf16 products", "sb3-sac")]
mean = lambda values: sum(values) / len(values)
print(f"Hopper-v5, {steps} steps, mean of {rounds} alternating rounds")
print("| trainer | threads | env-steps/s | vs SB3 (same algorithm, same threads) | vs SB3 per round (its own round's SB3) | vs itself at 1 thread |")
print("| --- | --- | --- | --- | --- | --- |")
for (who, threads) in sorted(rate, key=lambda k: ([n[0] for n in names].index(k[0]), k[1])):
    name, base = next((n, b) for w, n, b in names if w == who)
    mine, sb3s = rate[(who, threads)], rate.get((base, threads), {})
    versus = f"{mean(list(mine.values())) / mean(list(sb3s.values())):.2f}x" if sb3s else ""
    per_round = ", ".join(f"{mine[r] / sb3s[r]:.2f}x" for r in sorted(mine) if r in sb3s)
    one = rate.get((who, 1))
    scaling = f"{mean(list(mine.values())) / mean(list(one.values())):.2f}x" if one and threads != 1 else ""
    print(f"| {name} | {threads} | {mean(list(mine.values())):.0f} | {versus} | {per_round} | {scaling} |")
PY
