"""Two-sided permutation test of two cells' final and max average returns.

    python3 benches/permutation_test.py 'docs/results/mujoco-100k/d2q/runs/td3_Hopper-v5_seed*' \
        'docs/results/mujoco-100k/d2q/runs/d2q_Hopper-v5_seed*'

Each argument is a glob of run directories (each with its eval.csv). For the final return (the last
evaluation) and the max average return (the highest mean of 10 consecutive evaluations, as
`d2q report` computes it), prints each cell's mean ± population std and the p-value: the share of
all ways to split the pooled runs into two groups of the same sizes whose difference of means is at
least the observed one (every split when there are at most a million, as for 10 runs against 10;
beyond, as for 20 against 20, 100,000 seeded random splits, `(1 + hits) / (1 + 100000)`, as
`d2q report` counts them); and the 95% percentile-bootstrap interval of the difference of means (A
minus B; 100,000 resamples of each cell with replacement, seed 0), also as a share of B's mean.
Used for docs/results.md; needs only Python's standard library.
"""
import csv
import glob
import random
import sys
from itertools import combinations
from math import comb
from statistics import mean, pstdev

WINDOW = 10
EXACT_SPLITS = 1_000_000
RANDOM_SPLITS = 100_000


def returns(run_dir):
    with open(f"{run_dir}/eval.csv") as f:
        return [float(row["return_mean"]) for row in csv.DictReader(f)]


def max_average(values):
    window = min(WINDOW, len(values))
    return max(mean(values[i:i + window]) for i in range(len(values) - window + 1))


def p_value(a, b, seed=0):
    """Two-sided p of mean(a) - mean(b): over every split of the pooled runs into groups of a's and
    b's sizes when there are at most EXACT_SPLITS, else over RANDOM_SPLITS seeded random ones
    (counting the observed split once more, so the p is never 0)."""
    pooled, observed = a + b, abs(mean(a) - mean(b))
    total_sum, n_a, n_b = sum(pooled), len(a), len(b)
    exact = comb(len(pooled), n_a) <= EXACT_SPLITS
    if exact:
        splits = combinations(pooled, n_a)
    else:
        rng = random.Random(seed)
        splits = (rng.sample(pooled, n_a) for _ in range(RANDOM_SPLITS))
    total = hits = 0
    for left in splits:
        left_sum = sum(left)
        total += 1
        hits += abs(left_sum / n_a - (total_sum - left_sum) / n_b) >= observed - 1e-9
    return hits / total if exact else (1 + hits) / (1 + total)


def bootstrap_interval(a, b, resamples=100_000, level=0.95, seed=0):
    """The percentile-bootstrap interval of mean(a) - mean(b), each cell resampled on its own."""
    rng = random.Random(seed)
    return percentile_interval([mean(rng.choices(a, k=len(a))) - mean(rng.choices(b, k=len(b))) for _ in range(resamples)], level)


def percentile_interval(resampled, level=0.95):
    """The central `level` interval of the resampled statistics (the percentile bootstrap's)."""
    resampled, tail = sorted(resampled), (1 - level) / 2
    return resampled[int(tail * len(resampled))], resampled[int((1 - tail) * len(resampled)) - 1]


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: python3 benches/permutation_test.py 'RUN_DIR_GLOB_A' 'RUN_DIR_GLOB_B'")
    cells = [sorted(glob.glob(pattern)) for pattern in sys.argv[1:]]
    for pattern, runs in zip(sys.argv[1:], cells):
        if len(runs) < 2:
            sys.exit(f"error: {pattern} matches {len(runs)} run directories; a cell needs at least 2")
    curves = [[returns(run) for run in runs] for runs in cells]
    for name, metric in [("final return", lambda r: r[-1]), ("max average return", max_average)]:
        a, b = ([metric(c) for c in cell] for cell in curves)
        low, high = bootstrap_interval(a, b)
        share = f" ({low / mean(b):+.0%} to {high / mean(b):+.0%})" if mean(b) > 0 else ""
        print(
            f"{name}: {mean(a):.0f} ± {pstdev(a):.0f} (n={len(a)}) against {mean(b):.0f} ± {pstdev(b):.0f} (n={len(b)}): "
            f"difference {mean(a) - mean(b):+.0f}, two-sided p = {p_value(a, b):.3f}, 95% bootstrap interval [{low:+.0f}, {high:+.0f}]{share}"
        )


if __name__ == "__main__":
    main()
