"""The standardised-sum null on ideal batch means: normal, independent batches of p correlated columns.

    python scripts/calibration/standardised_sum_null.py [--batches 20 50] [--columns 8] [--draws 4000]

Redoes the residual route's batch statistic (rust/src/large_n/residual.rs, batch_standardised_sum:
T = sum_c b mean_c^2 / var_c, T / p against F(nu, b - 1) with nu = p^2 / tr C^2 and the bias-corrected
squared correlations) in numpy on draws where every assumption of that null holds, and prints the
rejection rate at alpha for equicorrelated columns. A rate near alpha here and far from it on a
calibration cell says the cell's departure is in its batch means (non-normal, biased), not in the
F approximation.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import stats


def standardised_sum_pvalue(means: np.ndarray) -> float:
    b, p = means.shape
    mu = means.mean(axis=0)
    cov = np.atleast_2d(np.cov(means, rowvar=False, ddof=1))
    var = np.diag(cov)
    stat = float(np.sum(b * mu**2 / var))
    r2 = cov**2 / np.outer(var, var)
    off = r2[np.tril_indices(p, -1)]
    trace_c2 = p + 2.0 * np.sum(np.maximum(off - (1.0 - off) / (b - 2.0), 0.0))
    return float(stats.f.sf(stat / p, p * p / trace_c2, b - 1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[20, 50])
    parser.add_argument("--columns", type=int, default=8)
    parser.add_argument("--correlations", type=float, nargs="+", default=[0.0, 0.5, 0.9])
    parser.add_argument("--draws", type=int, default=4000)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.Generator(np.random.PCG64(args.seed))
    p = args.columns
    print("| batches | columns | correlation | draws | rejection rate [95% CI] |")
    print("| --- | --- | --- | --- | --- |")
    for b in args.batches:
        for rho in args.correlations:
            chol = np.linalg.cholesky(rho * np.ones((p, p)) + (1.0 - rho) * np.eye(p))
            rejected = sum(
                standardised_sum_pvalue(rng.standard_normal((b, p)) @ chol.T) <= args.alpha for _ in range(args.draws)
            )
            ci = stats.binomtest(rejected, args.draws).proportion_ci(0.95)
            print(f"| {b} | {p} | {rho} | {args.draws} | {rejected / args.draws:.3f} [{ci.low:.3f}, {ci.high:.3f}] |")


if __name__ == "__main__":
    main()
