"""How correlated are the twin critics' errors once the return's level is taken out?

d2q's `error_corr` is the Pearson correlation of the two critics' errors `(q1 - G, q2 - G)` over
the states an evaluation counts (docs/experiments.md, "Estimation bias"). Two critics that both
underestimate in proportion to the return would correlate near 1 through that shared trend alone,
however independent the rest of their errors. This script reads the per-state values that
`d2q eval --steps-out` writes and prints, per file, beside the plain correlation (the same number
as d2q's):

- the partial correlation of the errors given G: the correlation of what is left of each error
  after its least-squares line in G is taken out (the same as the partial correlation of q1 and
  q2 given G, since each error is its critic's value minus G);
- each critic's error spread and the spread of their difference `q1 - q2`: how far apart the
  critics are, against how far each is from the return.

    d2q eval runs/d2q-Hopper-v5-seed0 --steps-out steps.csv
    .venv/bin/python examples/python/error_correlation.py steps.csv [more.csv ...]

Only states whose return counts (the `counted` column: its tail not cut by a time limit) are used,
as d2q does. Runs with one critic (DDPG) have no `q2` column and are refused.
"""

import csv
import sys

import numpy as np


def residual(y, x):
    """What is left of `y` after its least-squares line in `x`."""
    slope, intercept = np.polyfit(x, y, 1)
    return y - (slope * x + intercept)


def summary(path):
    """The line this script prints for one `--steps-out` file."""
    with open(path, newline="") as file:
        rows = [row for row in csv.DictReader(file) if row["counted"] == "true"]
    if not rows:
        sys.exit(f"{path}: no counted states (an episode needs 459 steps before its time limit at gamma 0.99)")
    if "q2" not in rows[0]:
        sys.exit(f"{path}: no q2 column: the run has one critic, so there is no error correlation")
    g = np.array([float(row["return"]) for row in rows])
    q1 = np.array([float(row["q1"]) for row in rows])
    q2 = np.array([float(row["q2"]) for row in rows])
    e1, e2 = q1 - g, q2 - g
    plain = np.corrcoef(e1, e2)[0, 1]
    given_g = np.corrcoef(residual(e1, g), residual(e2, g))[0, 1]
    return (
        f"{path}: {len(rows)} states, errors' correlation {plain:.4f}, given G {given_g:.4f}; "
        f"error sd {e1.std():.2f} (q1) and {e2.std():.2f} (q2), q1 - q2 sd {(q1 - q2).std():.2f}, G sd {g.std():.2f}"
    )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: error_correlation.py STEPS.csv [...]  (files from `d2q eval RUN --steps-out STEPS.csv`)")
    for path in sys.argv[1:]:
        print(summary(path))
