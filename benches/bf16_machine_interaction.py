"""Does bf16's effect on TD3 depend on the machine? The earlier nine-seed study against the ablation's corners.

    .venv/bin/python benches/bf16_machine_interaction.py

The earlier study (TD3, Hopper-v5, 100k steps, 5 evaluation episodes, an older binary on a CPU with
bfloat16 instructions) left only its per-seed max average returns, quoted in docs/performance.md
and repeated below; its runs were not committed. The ablation's all-float32 and all-bf16 corners
(this AMD EPYC, no bfloat16 instructions, 10 evaluation episodes) are read from
docs/results/bf16-ablation. Prints each comparison's difference of means and its two-sided
permutation p-value: exact (permutation_test.py's) for bf16 against float32 within each study and
for each precision across the two studies; for the interaction, the difference of the two
within-study differences, Monte Carlo over 200,000 seeded relabellings of the precision labels
within each study. Needs only Python's
standard library.
"""
import glob
import os
import random
import sys
from statistics import mean, pstdev

sys.path.insert(0, os.path.dirname(__file__))
from permutation_test import max_average, p_value, returns  # noqa: E402

EARLIER_F32 = [433, 822, 495, 593, 838, 594, 455, 774, 573]
EARLIER_BF16 = [533, 459, 338, 380, 605, 411, 732, 455, 537]
CORNER = "docs/results/bf16-ablation/runs/target-precision{0}_actor-precision{0}_critic-precision{0}_seed*"
RELABELLINGS = 200_000


def corner(precision):
    runs = sorted(glob.glob(CORNER.format(precision)))
    if len(runs) < 2:
        sys.exit(f"error: {CORNER.format(precision)} matches {len(runs)} runs; run this from the repository root")
    return [max_average(returns(run)) for run in runs]


def interaction(earlier_bf16, earlier_f32, here_bf16, here_f32):
    return (mean(here_bf16) - mean(here_f32)) - (mean(earlier_bf16) - mean(earlier_f32))


def p_interaction(eb, ef, hb, hf, seed=1):
    rng, observed, hits = random.Random(seed), abs(interaction(eb, ef, hb, hf)), 0
    earlier, here = eb + ef, hb + hf
    for _ in range(RELABELLINGS):
        rng.shuffle(earlier)
        rng.shuffle(here)
        hits += abs(interaction(earlier[: len(eb)], earlier[len(eb) :], here[: len(hb)], here[len(hb) :])) >= observed - 1e-9
    return hits / RELABELLINGS


def main():
    here_f32, here_bf16 = corner("f32"), corner("bf16")
    for name, values in [("earlier, float32", EARLIER_F32), ("earlier, bf16", EARLIER_BF16), ("EPYC corner, float32", here_f32), ("EPYC corner, bf16", here_bf16)]:
        print(f"{name}: {mean(values):.0f} ± {pstdev(values):.0f} (n={len(values)})")
    for name, a, b in [
        ("earlier: bf16 - float32", EARLIER_BF16, EARLIER_F32),
        ("EPYC: bf16 - float32", here_bf16, here_f32),
        ("float32: EPYC - earlier", here_f32, EARLIER_F32),
        ("bf16: EPYC - earlier", here_bf16, EARLIER_BF16),
    ]:
        print(f"{name}: {mean(a) - mean(b):+.0f}, p = {p_value(a, b):.4f}")
    print(f"interaction (EPYC's bf16 effect - the earlier one): {interaction(EARLIER_BF16, EARLIER_F32, here_bf16, here_f32):+.0f}, "
          f"p = {p_interaction(EARLIER_BF16, EARLIER_F32, here_bf16, here_f32):.4f}")


if __name__ == "__main__":
    main()
