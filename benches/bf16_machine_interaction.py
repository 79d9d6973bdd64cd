"""Does bf16's effect on TD3 depend on the machine? TD3 on Hopper-v5, bf16 against float32, on four CPUs.

    .venv/bin/python benches/bf16_machine_interaction.py

The studies (TD3, Hopper-v5, 100k steps, max average return):
- earlier: an older binary on an Intel Xeon with AMX and AVX512-BF16, 5 evaluation episodes. It
  left only its per-seed max average returns, quoted in docs/performance.md and repeated below; its
  runs were not committed. (That binary trains bf16 byte for byte as today's does:
  docs/results/bf16-binary-check.)
- EPYC: the bf16 ablation's all-float32 and all-bf16 corners (AMD EPYC, no bfloat16 instructions,
  10 evaluation episodes), read from docs/results/bf16-ablation.
- Xeon: configs/results/bf16-td3-hopper-xeon.toml (Intel Xeon with AVX-512, no bfloat16
  instructions, 10 evaluation episodes), read from docs/results/bf16-td3-hopper-xeon once each of
  its cells holds 2 finished runs.
- AMX: configs/results/bf16-td3-hopper-amx.toml (an Intel Xeon with AMX-BF16 and AVX512-BF16, the
  kind of CPU where `precision = "auto"` picks bf16, 10 evaluation episodes), read from
  docs/results/bf16-td3-hopper-amx likewise. Its float32 runs are the Xeon study's, byte for byte
  (the same MKL float32 kernels on both Intel CPUs; the script checks each seed's eval.csv), so it
  is not an independent study: it adds bf16 runs whose products are summed by AMX instead of MKL's
  emulation. It is compared with the Xeon seed by seed and left out of the pooled effect and the
  interactions.

Prints each cell's mean ± std; within each study bf16 minus float32 with its two-sided
permutation p-value (permutation_test.py's); across each pair of studies the difference of each
precision and the interaction, the difference of the two within-study differences (Monte
Carlo over 200,000 seeded relabellings of the precision labels within each study); and the pooled
effect of bf16 over all studies, relabelled within each study, with its 95% bootstrap interval
(each cell resampled within its study). p-values between two cells are exact up to a million
splits, Monte Carlo beyond (permutation_test.py). Needs only Python's standard
library.
"""
import glob
import os
import random
import sys
from itertools import combinations
from statistics import mean, pstdev

sys.path.insert(0, os.path.dirname(__file__))
from permutation_test import bootstrap_interval, max_average, p_value, percentile_interval, returns  # noqa: E402

EARLIER = {"f32": [433, 822, 495, 593, 838, 594, 455, 774, 573], "bf16": [533, 459, 338, 380, 605, 411, 732, 455, 537]}
EPYC = "docs/results/bf16-ablation/runs/target-precision{0}_actor-precision{0}_critic-precision{0}_seed*"
XEON = "docs/results/bf16-td3-hopper-xeon/runs/precision{0}_seed*"
AMX = "docs/results/bf16-td3-hopper-amx/runs/precision{0}_seed*"
RELABELLINGS = 200_000
RESAMPLES = 100_000


def finished(run):
    """Whether the run's eval.csv reached 100k steps."""
    return open(f"{run}/eval.csv").read().splitlines()[-1].startswith("100000,")


def finished_runs(pattern, precision):
    """The max average returns of the runs matching pattern whose eval.csv reached 100k steps."""
    runs = [run for run in sorted(glob.glob(pattern.format(precision))) if finished(run)]
    return [max_average(returns(run)) for run in runs]


def studies():
    found = [("earlier", EARLIER)]
    for name, pattern in [("EPYC", EPYC), ("Xeon", XEON)]:
        cells = {precision: finished_runs(pattern, precision) for precision in ("f32", "bf16")}
        if name == "EPYC" and min(map(len, cells.values())) < 2:
            sys.exit(f"error: {pattern.format('*')} holds fewer than 2 finished runs per precision; run this from the repository root")
        if min(map(len, cells.values())) >= 2:
            found.append((name, cells))
    return found


def amx_against_xeon():
    """The AMX study beside the Xeon's on the seeds both finished: how many float32 runs are the
    same bytes, each precision's mean, bf16 - float32 within each, and AMX's bf16 against the Xeon's."""
    def by_seed(pattern, precision):
        return {run.rsplit("seed", 1)[1]: run for run in glob.glob(pattern.format(precision)) if finished(run)}

    amx = {p: by_seed(AMX, p) for p in ("f32", "bf16")}
    xeon = {p: by_seed(XEON, p) for p in ("f32", "bf16")}
    seeds = sorted(set(amx["f32"]) & set(amx["bf16"]) & set(xeon["f32"]) & set(xeon["bf16"]), key=int)
    if len(seeds) < 2:
        return
    same = sum(open(f"{amx['f32'][s]}/eval.csv").read() == open(f"{xeon['f32'][s]}/eval.csv").read() for s in seeds)
    print(f"AMX against Xeon, seeds {seeds[0]} to {seeds[-1]} ({len(seeds)}): float32 eval.csv byte-identical for {same} of {len(seeds)} seeds")
    cells = {name: {p: [max_average(returns(study[p][s])) for s in seeds] for p in ("f32", "bf16")} for name, study in [("AMX", amx), ("Xeon", xeon)]}
    for name, c in cells.items():
        low, high = bootstrap_interval(c["bf16"], c["f32"])
        print(f"  {name}: float32 {mean(c['f32']):.0f} ± {pstdev(c['f32']):.0f}, bf16 {mean(c['bf16']):.0f} ± {pstdev(c['bf16']):.0f}; "
              f"bf16 - float32 {effect(c):+.0f}, p = {p_value(c['bf16'], c['f32']):.4f}, 95% bootstrap interval [{low:+.0f}, {high:+.0f}]")
    a, x = cells["AMX"]["bf16"], cells["Xeon"]["bf16"]
    print(f"  bf16: AMX - Xeon: {mean(a) - mean(x):+.0f}, p = {p_value(a, x):.4f}")
    both = a + x
    low, high = bootstrap_interval(both, cells["Xeon"]["f32"])
    print(f"  both machines' bf16 ({len(both)} runs) - float32: {mean(both) - mean(cells['Xeon']['f32']):+.0f}, "
          f"p = {p_value(both, cells['Xeon']['f32']):.4f}, 95% bootstrap interval [{low:+.0f}, {high:+.0f}]")


def effect(cells):
    return mean(cells["bf16"]) - mean(cells["f32"])


def p_relabelled(statistic, studies_cells, seed=1):
    """Two-sided Monte Carlo p of statistic(list of cells), precision labels shuffled within each study."""
    rng, observed, hits = random.Random(seed), abs(statistic(studies_cells)), 0
    pools = [(cells["bf16"] + cells["f32"], len(cells["bf16"])) for cells in studies_cells]
    for _ in range(RELABELLINGS):
        shuffled = []
        for pool, n_bf16 in pools:
            rng.shuffle(pool)
            shuffled.append({"bf16": pool[:n_bf16], "f32": pool[n_bf16:]})
        hits += abs(statistic(shuffled)) >= observed - 1e-9
    return hits / RELABELLINGS


def pooled_effect(studies_cells):
    bf16 = [v for cells in studies_cells for v in cells["bf16"]]
    f32 = [v for cells in studies_cells for v in cells["f32"]]
    return mean(bf16) - mean(f32)


def pooled_interval(studies_cells, level=0.95, seed=0):
    """The percentile-bootstrap interval of pooled_effect, each cell of each study resampled on its own."""
    rng = random.Random(seed)
    effects = [pooled_effect([{p: rng.choices(cells[p], k=len(cells[p])) for p in ("bf16", "f32")} for cells in studies_cells]) for _ in range(RESAMPLES)]
    return percentile_interval(effects, level)


def main():
    found = studies()
    for name, cells in found:
        for precision in ("f32", "bf16"):
            values = cells[precision]
            print(f"{name}, {precision}: {mean(values):.0f} ± {pstdev(values):.0f} (n={len(values)})")
    for name, cells in found:
        low, high = bootstrap_interval(cells["bf16"], cells["f32"])
        print(f"{name}: bf16 - float32: {effect(cells):+.0f}, p = {p_value(cells['bf16'], cells['f32']):.4f}, 95% bootstrap interval [{low:+.0f}, {high:+.0f}]")
    for (a_name, a), (b_name, b) in combinations(found, 2):
        for precision in ("f32", "bf16"):
            print(f"{precision}: {b_name} - {a_name}: {mean(b[precision]) - mean(a[precision]):+.0f}, p = {p_value(b[precision], a[precision]):.4f}")
        print(f"interaction ({b_name}'s bf16 effect - {a_name}'s): {effect(b) - effect(a):+.0f}, "
              f"p = {p_relabelled(lambda s: effect(s[1]) - effect(s[0]), [a, b]):.4f}")
    cells = [cells for _, cells in found]
    low, high = pooled_interval(cells)
    f32_mean = mean(v for c in cells for v in c["f32"])
    print(f"pooled over {', '.join(name for name, _ in found)}: bf16 - float32: {pooled_effect(cells):+.0f}, "
          f"p = {p_relabelled(pooled_effect, cells):.4f} (relabelled within each study), "
          f"95% bootstrap interval [{low:+.0f}, {high:+.0f}] ({low / f32_mean:+.0%} to {high / f32_mean:+.0%} of float32's {f32_mean:.0f})")
    amx_against_xeon()


if __name__ == "__main__":
    main()
