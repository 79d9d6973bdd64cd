"""Does bf16's effect on TD3 depend on the machine? TD3 on Hopper-v5, bf16 against float32, on three CPUs.

    .venv/bin/python benches/bf16_machine_interaction.py [--figure]

The studies (TD3, Hopper-v5, 100k steps, 10 evaluation episodes, max average return):
- EPYC: an AMD EPYC without bfloat16 instructions (bf16 through MKL's path for such CPUs). Seeds 0
  to 9 are the bf16 ablation's all-float32 and all-bf16 corners (docs/results/bf16-ablation), seeds
  10 to 29 are configs/results/bf16-td3-hopper-epyc.toml's (docs/results/bf16-td3-hopper-epyc).
- AMX: configs/results/bf16-td3-hopper-amx.toml, an Intel Xeon with AMX-BF16 and AVX512-BF16 (the
  kind of CPU where `precision = "auto"` picks bf16).
- Xeon: configs/results/bf16-td3-hopper-xeon.toml, an Intel Xeon with AVX-512 and no bfloat16
  instructions. Its float32 runs are the AMX study's, byte for byte (both Intel CPUs run MKL's same
  float32 kernels; the script checks each seed's eval.csv), so it is not an independent study: it
  adds bf16 runs whose products MKL's emulation sums where AMX's tiles sum the AMX study's. It is
  compared with the AMX study seed by seed and left out of the interaction and the pooled effect.
- earlier: the first study, an older binary on an Intel CPU with AMX, 5 evaluation episodes. It
  left only its per-seed max average returns (docs/results.md, repeated below). That binary
  trains bf16 byte for byte as today's does (docs/results/bf16-binary-check), and float32 training
  is unchanged too, so its runs are the AMX study's seeds 0 to 8 evaluated over 5 episodes instead
  of 10: the script shows how closely the two agree seed by seed (independent runs of one seed do
  not: a run is chaotic in its rounding, as the Xeon's bf16 against AMX's shows) and leaves it out
  of the tests.

Prints each study's cells (mean ± std); within each, bf16 minus float32 with its two-sided
permutation p-value (permutation_test.py's: exact up to a million splits, Monte Carlo beyond) and
95% bootstrap interval; the EPYC's blocks of ten seeds apart (one sweep's each); between EPYC and
AMX the difference of each precision and the interaction, the difference of the two within-study
effects (Monte Carlo over 200,000 seeded relabellings of the precision labels within each study); the pooled
effect of bf16 over EPYC and AMX, relabelled within each study, with its bootstrap interval; the
same on only the seeds trained after each machine's first result (a replication); and
the AMX study beside the Xeon's and the earlier one seed by seed. `--figure` also draws every run
of the EPYC, AMX and Xeon studies (and the AMX's float32-targets cell) as docs/figures/bf16-by-cpu.svg. Needs only Python's standard
library; run it from the repository root.
"""
import glob
import os
import random
import sys
from statistics import correlation, mean, pstdev

sys.path.insert(0, os.path.dirname(__file__))
from permutation_test import bootstrap_interval, max_average, p_value, percentile_interval, returns  # noqa: E402

EARLIER = {"f32": [433, 822, 495, 593, 838, 594, 455, 774, 573], "bf16": [533, 459, 338, 380, 605, 411, 732, 455, 537]}
EPYC = ["docs/results/bf16-ablation/runs/target-precision{0}_actor-precision{0}_critic-precision{0}_seed*",
        "docs/results/bf16-td3-hopper-epyc/runs/precision{0}_seed*"]
XEON = ["docs/results/bf16-td3-hopper-xeon/runs/precision{0}_seed*"]
AMX = ["docs/results/bf16-td3-hopper-amx/runs/precision{0}_seed*"]
AMX_F32_TARGETS = ["docs/results/bf16-f32-targets-amx/runs/target-precisionf32_seed*"]
FIGURE = "docs/figures/bf16-by-cpu.svg"
PRECISIONS = ("f32", "bf16")
RELABELLINGS = 200_000
RESAMPLES = 100_000


def finished(run):
    """Whether the run's eval.csv reached 100k steps."""
    return open(f"{run}/eval.csv").read().splitlines()[-1].startswith("100000,")


def by_seed(patterns, precision):
    """The finished runs of one precision matching any of patterns, by seed (an int)."""
    runs = {}
    for pattern in patterns:
        for run in glob.glob(pattern.format(precision)):
            seed = int(run.rsplit("seed", 1)[1])
            if seed in runs:
                sys.exit(f"error: seed {seed} of {precision} is both {runs[seed]} and {run}; a study holds one run per seed")
            if finished(run):
                runs[seed] = run
    return runs


def paired_seeds(patterns):
    """The seeds whose runs of both precisions finished, in order."""
    return sorted(set(by_seed(patterns, "f32")) & set(by_seed(patterns, "bf16")))


def study(patterns, seeds=None):
    """{precision: [max average return]} over the given seeds (default: every finished seed), by seed."""
    runs = {p: by_seed(patterns, p) for p in PRECISIONS}
    if seeds is None:
        seeds = {p: sorted(runs[p]) for p in PRECISIONS}
    else:
        seeds = {p: seeds for p in PRECISIONS}
    return {p: [max_average(returns(runs[p][s])) for s in seeds[p]] for p in PRECISIONS}


def effect(cells):
    return mean(cells["bf16"]) - mean(cells["f32"])


def describe(name, cells):
    low, high = bootstrap_interval(cells["bf16"], cells["f32"])
    sizes = "/".join(str(len(cells[p])) for p in PRECISIONS)
    print(f"{name} (n = {sizes}): float32 {mean(cells['f32']):.0f} ± {pstdev(cells['f32']):.0f}, "
          f"bf16 {mean(cells['bf16']):.0f} ± {pstdev(cells['bf16']):.0f}; bf16 - float32 {effect(cells):+.0f}, "
          f"p = {p_value(cells['bf16'], cells['f32']):.4f}, 95% bootstrap interval [{low:+.0f}, {high:+.0f}]")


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
    effects = [pooled_effect([{p: rng.choices(cells[p], k=len(cells[p])) for p in PRECISIONS} for cells in studies_cells]) for _ in range(RESAMPLES)]
    return percentile_interval(effects, level)


def epyc_against_amx(epyc, amx):
    for precision in PRECISIONS:
        a, e = amx[precision], epyc[precision]
        print(f"{precision}: AMX - EPYC: {mean(a) - mean(e):+.0f}, p = {p_value(a, e):.4f}")
    print(f"interaction (AMX's bf16 effect - EPYC's): {effect(amx) - effect(epyc):+.0f}, "
          f"p = {interaction_p(epyc, amx):.4f}")
    cells = [epyc, amx]
    low, high = pooled_interval(cells)
    f32_mean = mean(v for c in cells for v in c["f32"])
    print(f"pooled over EPYC and AMX: bf16 - float32: {pooled_effect(cells):+.0f}, "
          f"p = {p_relabelled(pooled_effect, cells):.4f} (relabelled within each study), "
          f"95% bootstrap interval [{low:+.0f}, {high:+.0f}] ({low / f32_mean:+.0%} to {high / f32_mean:+.0%} of float32's {f32_mean:.0f})")


def interaction_p(epyc, amx):
    return p_relabelled(lambda s: effect(s[1]) - effect(s[0]), [epyc, amx])


def replication():
    """EPYC against AMX on only the seeds trained after each machine's first result was seen (the
    EPYC's seeds 10 on, after the ablation's corners; the AMX's 9 on, after the earlier study's 0 to
    8), so the question was not asked of the same runs that answer it."""
    epyc_seeds = [s for s in paired_seeds(EPYC) if s >= 10]
    amx_seeds = [s for s in paired_seeds(AMX) if s >= 9]
    if len(epyc_seeds) < 2 or len(amx_seeds) < 2:
        return
    epyc, amx = study(EPYC, epyc_seeds), study(AMX, amx_seeds)
    print(f"replication, seeds trained after each machine's first result (EPYC {epyc_seeds[0]} to {epyc_seeds[-1]}, "
          f"AMX {amx_seeds[0]} to {amx_seeds[-1]}):")
    describe("  EPYC", epyc)
    describe("  AMX", amx)
    print(f"  interaction (AMX's bf16 effect - EPYC's): {effect(amx) - effect(epyc):+.0f}, p = {interaction_p(epyc, amx):.4f}")


def amx_against_xeon():
    """The AMX study beside the Xeon's on the seeds both finished: how many float32 runs are the
    same bytes, each precision's mean, bf16 - float32 within each, and AMX's bf16 against the Xeon's."""
    amx = {p: by_seed(AMX, p) for p in PRECISIONS}
    xeon = {p: by_seed(XEON, p) for p in PRECISIONS}
    seeds = sorted(set(amx["f32"]) & set(amx["bf16"]) & set(xeon["f32"]) & set(xeon["bf16"]))
    if len(seeds) < 2:
        return
    same = sum(open(f"{amx['f32'][s]}/eval.csv").read() == open(f"{xeon['f32'][s]}/eval.csv").read() for s in seeds)
    print(f"AMX against Xeon, seeds {seeds[0]} to {seeds[-1]} ({len(seeds)}): float32 eval.csv byte-identical for {same} of {len(seeds)} seeds")
    cells = {"AMX": study(AMX, seeds), "Xeon": study(XEON, seeds)}
    for name, c in cells.items():
        describe(f"  {name}", c)
    a, x = cells["AMX"]["bf16"], cells["Xeon"]["bf16"]
    print(f"  bf16: AMX - Xeon: {mean(a) - mean(x):+.0f}, p = {p_value(a, x):.4f}; "
          f"seed-by-seed correlation {correlation(a, x):+.2f} (the runs diverge: independent)")
    both = a + x
    low, high = bootstrap_interval(both, cells["Xeon"]["f32"])
    print(f"  both machines' bf16 ({len(both)} runs) - float32: {mean(both) - mean(cells['Xeon']['f32']):+.0f}, "
          f"p = {p_value(both, cells['Xeon']['f32']):.4f}, 95% bootstrap interval [{low:+.0f}, {high:+.0f}]")


def earlier_against_amx():
    """The earlier study's per-seed values beside the AMX study's same seeds: the same training runs
    evaluated over 5 instead of 10 episodes agree closely; independent runs would not."""
    seeds = list(range(len(EARLIER["f32"])))
    amx = study(AMX, seeds)
    for precision in PRECISIONS:
        e, a = EARLIER[precision], amx[precision]
        gap = mean(abs(x - y) for x, y in zip(e, a))
        print(f"earlier against AMX, {precision}, seeds 0 to {seeds[-1]}: correlation {correlation(e, a):+.3f}, "
              f"mean |difference| {gap:.0f} (means {mean(e):.0f} and {mean(a):.0f}): the same runs, not an independent study")


def cell(patterns):
    """Max average returns of the finished runs matching patterns (no precision in them), by seed."""
    runs = by_seed(patterns, "")
    return [max_average(returns(runs[s])) for s in sorted(runs)]


def figure(path, epyc, amx):
    """Every run's max average return as a dot, by CPU and precision, with each cell's mean and the
    95% bootstrap interval of that mean: an SVG written with the standard library only."""
    columns = [  # (CPU, cell, values, colour)
        ("AMD EPYC", "float32", epyc["f32"], "#1f77b4"),
        ("AMD EPYC", "bf16", epyc["bf16"], "#ff7f0e"),
        ("Xeon, AMX", "float32", amx["f32"], "#1f77b4"),
        ("Xeon, AMX", "bf16", amx["bf16"], "#ff7f0e"),
        ("Xeon, AMX", "bf16, f32 targets", cell(AMX_F32_TARGETS), "#9467bd"),
        ("Xeon, no bf16", "bf16", study(XEON)["bf16"], "#ff7f0e"),
    ]
    width, height, left, top, bottom, step = 760, 420, 70, 60, 90, 110
    top_value = 200 * (int(max(v for c in columns for v in c[2]) // 200) + 1)
    y = lambda v: top + (height - top - bottom) * (1 - v / top_value)  # noqa: E731
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" font-size="12">',
           f'<rect width="{width}" height="{height}" fill="white"/>',
           f'<text x="{width / 2}" y="22" text-anchor="middle" font-size="15">TD3 on Hopper-v5, 100k steps: max average return per seed, by CPU</text>',
           f'<text x="{width / 2}" y="40" text-anchor="middle" fill="#555">bars: mean and its 95% bootstrap interval; '
           "the Xeon without bf16 instructions trains float32 as the AMX Xeon does, byte for byte</text>"]
    for v in range(0, top_value + 1, 200):
        out.append(f'<line x1="{left}" x2="{width - 10}" y1="{y(v):.1f}" y2="{y(v):.1f}" stroke="#ddd"/>')
        out.append(f'<text x="{left - 6}" y="{y(v) + 4:.1f}" text-anchor="end">{v}</text>')
    rng = random.Random(0)
    for i, (cpu, name, values, colour) in enumerate(columns):
        x = left + step * (i + 0.6)
        for j, v in enumerate(values):  # spread the dots sideways by seed so equal values stay apart
            dx = ((j * 7) % 11 - 5) * 3
            out.append(f'<circle cx="{x + dx:.1f}" cy="{y(v):.1f}" r="3.5" fill="{colour}" fill-opacity="0.55"/>')
        low, high = percentile_interval([mean(rng.choices(values, k=len(values))) for _ in range(20_000)])
        out.append(f'<line x1="{x + 30}" x2="{x + 30}" y1="{y(low):.1f}" y2="{y(high):.1f}" stroke="black" stroke-width="2"/>')
        out.append(f'<line x1="{x - 22}" x2="{x + 36}" y1="{y(mean(values)):.1f}" y2="{y(mean(values)):.1f}" stroke="black" stroke-width="2"/>')
        out.append(f'<text x="{x + 40}" y="{y(mean(values)) + 4:.1f}">{mean(values):.0f}</text>')
        base = height - bottom + 18
        out.append(f'<text x="{x}" y="{base}" text-anchor="middle">{name}</text>')
        out.append(f'<text x="{x}" y="{base + 16}" text-anchor="middle" fill="#555">n = {len(values)}</text>')
        if i == 0 or columns[i - 1][0] != cpu:
            span = sum(1 for c in columns if c[0] == cpu)
            centre = left + step * (i + 0.6 + (span - 1) / 2)
            out.append(f'<text x="{centre}" y="{base + 38}" text-anchor="middle" font-weight="bold">{cpu}</text>')
            if i:
                out.append(f'<line x1="{x - step / 2}" x2="{x - step / 2}" y1="{top}" y2="{height - bottom + 50}" stroke="#999" stroke-dasharray="4 3"/>')
    out.append(f'<text x="16" y="{(top + height - bottom) / 2}" transform="rotate(-90 16 {(top + height - bottom) / 2})" '
               'text-anchor="middle">max average return (10 evaluations)</text>')
    out.append('</svg>')
    with open(path, "w") as f:
        f.write("\n".join(out) + "\n")
    print(f"wrote {path}: a dot per run, the mean as a bar with its 95% bootstrap interval")


def main():
    epyc, amx = study(EPYC), study(AMX)
    if min(len(epyc[p]) for p in PRECISIONS) < 2 or min(len(amx[p]) for p in PRECISIONS) < 2:
        sys.exit("error: the EPYC and AMX studies need 2 finished runs per precision; run this from the repository root")
    describe("EPYC", epyc)
    seeds = paired_seeds(EPYC)
    for block in range(0, max(seeds) + 1, 10):  # each sweep's ten seeds apart
        shared = [s for s in seeds if block <= s < block + 10]
        if len(shared) >= 2:
            describe(f"  EPYC seeds {shared[0]} to {shared[-1]}", study(EPYC, shared))
    describe("AMX", amx)
    epyc_against_amx(epyc, amx)
    replication()
    amx_against_xeon()
    earlier_against_amx()
    if "--figure" in sys.argv:
        figure(FIGURE, epyc, amx)


if __name__ == "__main__":
    main()
