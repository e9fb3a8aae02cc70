"""Regression error of the residual route's out-of-fold fits against a generator's known E[feature | z].

    python scripts/calibration/residual_regression_error.py [--n 20000] [--repeats 5] [--copies 20]
        [--cell nonlinear:6 single-index:3] [--landmarks M] [--pilot-size 400] [--extra-features 1]
        [--ridge-scale 1.0]

Needs a core built with the `test-hooks` feature (scripts/test.sh builds one). For each null problem:
the features of each side (z-scored x and `--extra-features` random Fourier features of it; the
route's default is none, this script's one, to show the product columns it would add; the same for
y) and their out-of-fold residuals come from the core; E[feature | z] is estimated by averaging the
features of `--copies` fresh noise draws on the same z (the feature map depends on the seed only).
Printed per side: the fitted error's mean square relative to the residual variance (Monte-Carlo noise
subtracted); per product column the bias the errors put into the statistic in null standard
deviations, sqrt(n) mean(e_x e_y) / sd(r_x r_y); the Hotelling noncentrality of that bias vector,
n b' C^-1 b with C the covariance of the product rows, and the rejection rate at alpha 0.05 it
implies for the route's F(p, 50 - p) null; and the observed Hotelling statistic with the row
covariance (chi-square with p dof under a calibrated null).
--landmarks defaults to the route's count at --n (focus_rs.large_n.residual_landmarks).
Seeds: problem r uses Generator(PCG64([0, 1, n, dz, r] (+ [11] for single-index))), as the null cells of
large_n_calibration.py.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from scipy.stats import f as f_dist
from scipy.stats import ncf

from focus_rs import _core, large_n


def correlated_normal(rng: np.random.Generator, n: int, d: int, rho: float = 0.5) -> np.ndarray:
    cov = rho ** np.abs(np.subtract.outer(np.arange(d), np.arange(d)))
    return rng.standard_normal((n, d)) @ np.linalg.cholesky(cov).T


def problem(scenario: str, n: int, dz: int, r: int):
    """(z, mean of x given z, mean of y given z, noise scale) of the calibration script's null."""
    key = [0, 1, n, dz, r] + ([11] if scenario == "single-index" else [])
    rng = np.random.Generator(np.random.PCG64(key))
    z = correlated_normal(rng, n, dz, 0.5)
    if scenario == "nonlinear":
        w_x = rng.normal(size=dz) / np.sqrt(dz)
        w_y = rng.normal(size=dz) / np.sqrt(dz)
        return z, np.sin(1.5 * z @ w_x) + 0.5 * np.tanh(z[:, -1]), np.cos(1.2 * z @ w_y) + 0.3 * z[:, 0] ** 2
    s = z.sum(axis=1) / np.sqrt(dz * (1 + 0.5 * (dz - 1)))
    return z, np.sin(2.0 * s), np.sin(2.0 * s) + 0.5 * s**2


def side(u: np.ndarray, z: np.ndarray, seed: int, tag: int, args) -> tuple[np.ndarray, np.ndarray]:
    overrides = {"pilot_size": args.pilot_size, "extra_features": args.extra_features}
    if args.landmarks is not None:
        overrides["landmarks"] = args.landmarks
    settings = large_n.residual_settings(u.shape[0], ridge_scale=args.ridge_scale, **overrides)
    return _core._large_n_residual_side_for_tests(u[:, None], z, seed, tag, settings)


def fitted_error(mean: np.ndarray, z: np.ndarray, seed: int, tag: int, rng: np.random.Generator, args):
    """(error of the fitted E[features | z], residuals, relative mean-square error per column)."""
    x = mean + 0.3 * rng.standard_normal(mean.shape[0])
    feats, resid = side(x, z, seed, tag, args)
    empty = np.zeros((z.shape[0], 0))
    copies = np.stack(
        [side(mean + 0.3 * rng.standard_normal(mean.shape[0]), empty, seed, tag, args)[0] for _ in range(args.copies)]
    )
    truth = copies.mean(axis=0)
    mc_var = copies.var(axis=0, ddof=1).mean(axis=0) / args.copies
    err = (feats - resid) - truth
    rel = (np.mean(err**2, axis=0) - mc_var) / np.var(resid, axis=0)
    return err, resid, rel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--copies", type=int, default=20)
    parser.add_argument("--cell", nargs="+", default=["nonlinear:6", "single-index:3"])
    parser.add_argument("--landmarks", type=int, default=None, help="default: the route's rule at --n")
    parser.add_argument("--pilot-size", type=int, default=400)
    parser.add_argument("--extra-features", type=int, default=1)
    parser.add_argument("--ridge-scale", type=float, default=None, help="Nystrom ridge over the GP noise")
    args = parser.parse_args()
    with open("/proc/loadavg") as handle:
        print("load average:", handle.read().split()[:3])
    landmarks = args.landmarks or large_n.residual_landmarks(args.n)
    for cell in args.cell:
        scenario, dz = cell.split(":")
        for r in range(args.repeats):
            z, mx, my = problem(scenario, args.n, int(dz), r)
            rng = np.random.default_rng([r, 99])
            ex, rx, rel_x = fitted_error(mx, z, r, 0, rng, args)
            ey, ry, rel_y = fitted_error(my, z, r, 1, rng, args)
            prod = (rx[:, :, None] * ry[:, None, :]).reshape(args.n, -1)
            bias = (ex[:, :, None] * ey[:, None, :]).reshape(args.n, -1).mean(axis=0)
            std_bias = np.sqrt(args.n) * bias / prod.std(axis=0)
            observed = np.sqrt(args.n) * prod.mean(axis=0) / prod.std(axis=0)
            # The Hotelling test sees the bias through the inverse covariance of the product
            # columns: a small bias along a low-variance direction counts for much. Its null is
            # F(p, b - p) with b = 50 batch means.
            cov = np.atleast_2d(np.cov(prod, rowvar=False))
            p = prod.shape[1]
            nc = args.n * bias @ np.linalg.solve(cov, bias)
            reject = float(ncf.sf(f_dist.ppf(0.95, p, 50 - p), p, 50 - p, nc))
            mean_prod = prod.mean(axis=0)
            hotelling = args.n * mean_prod @ np.linalg.solve(cov, mean_prod)
            print(
                f"{scenario} dz={dz} r={r} m={landmarks} pilot={args.pilot_size}: rel mse x {np.round(rel_x, 4)} "
                f"y {np.round(rel_y, 4)}; bias/sd {np.round(std_bias, 2)}; noncentrality {nc:.2f} "
                f"(rejects {reject:.2f} at 0.05); row-covariance Hotelling {hotelling:.2f}; "
                f"observed mean/sd {np.round(observed, 2)}",
                flush=True,
            )


if __name__ == "__main__":
    main()
