"""Fisher's exact test (two-sided, as scipy.stats.fisher_exact computes it) of two failure counts.

    python3 benches/fisher_exact.py 3/20 4/20      # failed/runs of one setting, then of the other

Prints each failure rate and the p-value: the probability, with the margins fixed, of a table at
most as likely as the one observed. Used for docs/results.md's failure-rate comparison; needs no
packages beyond Python's standard library.
"""
import sys
from math import comb


def fisher_two_sided(a, n1, b, n2):
    failed, total = a + b, n1 + n2
    def p(x):
        return comb(n1, x) * comb(n2, failed - x) / comb(total, failed)
    observed = p(a)
    lo, hi = max(0, failed - n2), min(n1, failed)
    return min(1.0, sum(p(x) for x in range(lo, hi + 1) if p(x) <= observed * (1 + 1e-7)))


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: python3 benches/fisher_exact.py FAILED/RUNS FAILED/RUNS")
    (a, n1), (b, n2) = (map(int, arg.split("/")) for arg in sys.argv[1:])
    print(f"{a}/{n1} ({a / n1:.0%}) against {b}/{n2} ({b / n2:.0%}): two-sided p = {fisher_two_sided(a, n1, b, n2):.3f}")


if __name__ == "__main__":
    main()
