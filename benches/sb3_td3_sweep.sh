#!/usr/bin/env bash
# Stable-Baselines3's TD3 on one task for many seeds, under d2q's protocol, two runs at a time,
# each written as a d2q run directory (benches/sb3_td3_run.py) so that `d2q report` and `d2q plot`
# put it beside d2q's own runs. Finished runs are skipped, so running it again resumes.
#
#   benches/sb3_td3_sweep.sh ENV SEEDS STEPS OUT_DIR [JOBS] [START_STEPS] [ALGO]
#   benches/sb3_td3_sweep.sh InvertedDoublePendulum-v5 0..20 25000 docs/results/idp-failure-rate/sb3-td3
#   benches/sb3_td3_sweep.sh Hopper-v5 0..5 50000 docs/results/sac/sb3-sac 2 10000 sac
#
# SEEDS is a range `A..B` (B excluded) or a comma-separated list. Runs go to
# OUT_DIR/<ENV>-seed<S>; their logs to OUT_DIR/<ENV>-seed<S>.log.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ $# -lt 4 ]; then
  echo "usage: benches/sb3_td3_sweep.sh ENV SEEDS STEPS OUT_DIR [JOBS] [START_STEPS] [ALGO: td3 or sac]" >&2
  exit 2
fi
env="$1" seeds="$2" steps="$3" out="$4" jobs="${5:-2}" start_steps="${6:-10000}" algo="${7:-td3}"
python="$("$root/benches/sb3_venv.sh")"
if [[ "$seeds" == *..* ]]; then
  seeds="$(seq -s, "${seeds%%..*}" "$(( ${seeds##*..} - 1 ))")"
fi
mkdir -p "$out"
tr ',' '\n' <<<"$seeds" | xargs -P "$jobs" -I{} sh -c '
  "$0" "$1" --algo "$6" --env "$2" --seed {} --steps "$3" --start-steps "$4" --run-dir "$5/$2-seed{}" >"$5/$2-seed{}.log" 2>&1 \
    && echo "sb3-$6 $2 seed {}: done" || echo "sb3-$6 $2 seed {}: FAILED (see $5/$2-seed{}.log)"
' "$python" "$root/benches/sb3_td3_run.py" "$env" "$steps" "$start_steps" "$out" "$algo"
