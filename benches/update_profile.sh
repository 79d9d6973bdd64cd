#!/usr/bin/env bash
# Where a training update's time goes: samples `d2q train` with `perf` (Hopper-v5, the default
# 400-300 networks, 1000 random steps, then one update per step, no evaluation until the end) for
# each algorithm and precision asked for, and prints the share of samples in each part: MKL's
# product kernels, MKL's operand packing and result scaling, d2q's bfloat16 conversions, Adam, the
# written-out passes' own loops, and the rest (MuJoCo, replay, libtorch's small ops, allocation).
# Needs `perf` (linux-tools) and permission to sample (`kernel.perf_event_paranoid` <= 2). Not
# part of the test suite.
#
#   benches/update_profile.sh [STEPS] [ALGOS] [PRECISIONS]   (defaults: 4000 "td3 d2q" "f32 bf16")
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
steps="${1:-4000}"
algos="${2:-td3 d2q}"
precisions="${3:-f32 bf16}"
command -v perf >/dev/null || { echo "error: perf not found; install linux-tools (perf) to profile" >&2; exit 1; }
"$root/setup/setup.sh"
(cd "$root" && cargo build --release --quiet -p d2q-cli)
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
grep -m1 "model name" /proc/cpuinfo || true
for algo in $algos; do
  for precision in $precisions; do
    perf record -q -F 999 -o "$work/perf.data" "$root/target/release/d2q" train --algo "$algo" --env Hopper-v5 \
      --steps "$steps" --set start_steps=1000 --set eval_every=1000000 --set eval_episodes=1 \
      --set agent.precision="$precision" --run-dir "$work/run-$algo-$precision" --quiet >/dev/null 2>&1
    echo "$algo, $precision ($steps steps):"
    perf report -i "$work/perf.data" --no-children --sort symbol --stdio 2>/dev/null | awk '
      /^ +[0-9.]+%/ {
        share = $1 + 0; symbol = $0
        if (symbol ~ /gemm_kernel|gemm_bf16|xgemm|sgemm_pst|xsgemv|gemv|amx|avx512_bf16/) part = "MKL products"
        else if (symbol ~ /scopy|copy_|pack|mscale/) part = "MKL packing and scaling"
        else if (symbol ~ /mkl::convert|to_bf16|bf16_vec/) part = "bfloat16 conversions"
        else if (symbol ~ /optimizer::/) part = "Adam"
        else if (symbol ~ /backprop::|cosine::/) part = "written-out passes (bias, ReLU, masks)"
        else part = "the rest"
        total[part] += share
      }
      END {
        n = split("MKL products|MKL packing and scaling|bfloat16 conversions|Adam|written-out passes (bias, ReLU, masks)|the rest", order, "|")
        for (i = 1; i <= n; i++) printf "  %-42s %5.1f%%\n", order[i], total[order[i]]
      }'
  done
done
