"""What the paper's Table 1 costs in core-hours, extrapolated from a short sweep of it.

    d2q sweep configs/paper-table1.toml --seeds 0 --set steps=20000 --set start_steps=1000 --jobs 1 --out sweeps/table1-cost
    python3 benches/table1_cost.py sweeps/table1-cost

Each run of the short sweep prints `final evaluation ... (N steps/s)` at the end of its log, N being
its steps over its whole wall time, evaluations included. With `start_steps = 1000` all but 5% of
its steps train, and with `eval_every = 5000` it evaluates as often per step as a 1M-step run, so
a 1M-step run of that task and algorithm is estimated at 1M / N seconds on one core (the growing
replay buffer and the 1% of random steps of the real protocol are left out). Table 1 has 5 seeds
of each: the last row adds them up.
"""

import json
import pathlib
import re
import sys

STEPS = 1_000_000
SEEDS = 5


def main(sweep):
    sweep = pathlib.Path(sweep)
    manifest = json.loads((sweep / "sweep.json").read_text())
    hours = {}
    for run in manifest["runs"]:
        point = {s["key"]: s["value"] for s in run["point"]}
        log = (sweep / "logs" / f"{run['name']}.log").read_text()
        speed = re.findall(r"over \d+ episodes \(([0-9.]+) steps/s\)", log)
        if not speed:
            sys.exit(f"{run['name']}: no finished run in its log; train the sweep to its end first")
        hours[(point["env"], point["algo"])] = STEPS / float(speed[-1]) / 3600
    envs = list(dict.fromkeys(env for env, _ in hours))
    algos = list(dict.fromkeys(algo for _, algo in hours))
    print("| task | " + " | ".join(algos) + " | all, 5 seeds |")
    print("| --- |" + " --- |" * (len(algos) + 1))
    for env in envs:
        row = [hours[(env, a)] for a in algos]
        print(f"| {env} | " + " | ".join(f"{h:.1f}" for h in row) + f" | {SEEDS * sum(row):.0f} |")
    totals = [SEEDS * sum(hours[(e, a)] for e in envs) for a in algos]
    print("| **Table 1, 5 seeds** | " + " | ".join(f"{t:.0f}" for t in totals) + f" | **{sum(totals):.0f}** |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
