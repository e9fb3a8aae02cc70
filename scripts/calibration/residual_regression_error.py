"""Regression error of the residual route's out-of-fold fits against a generator's known E[feature | z].

    python scripts/calibration/residual_regression_error.py [--n 20000] [--repeats 5] [--copies 20]
        [--cell nonlinear:6 single-index:3] [--landmarks 200] [--pilot-size 400] [--extra-features 1]

Needs a core built with the `test-hooks` feature (scripts/test.sh builds one). For each null problem:
the features of each side (z-scored x and its random Fourier feature, the same for y) and their
out-of-fold residuals come from the core; E[feature | z] is estimated by averaging the features of
`--copies` fresh noise draws on the same z (the feature map depends on the seed only). Printed per
side: the fitted error's mean square relative to the residual variance (Monte-Carlo noise
subtracted), and per product column the bias the errors put into the statistic in null standard
deviations, sqrt(n) mean(e_x e_y) / sd(r_x r_y) (a bias of about 1.5 in one column of four makes the
Hotelling test reject about a third of the time).
Seeds: problem r uses Generator(PCG64([0, 1, n, dz, r] (+ [11] for single-index))), as the null cells of
large_n_calibration.py.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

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
    settings = large_n.residual_settings(
        landmarks=args.landmarks, pilot_size=args.pilot_size, extra_features=args.extra_features
    )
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
    parser.add_argument("--landmarks", type=int, default=200)
    parser.add_argument("--pilot-size", type=int, default=400)
    parser.add_argument("--extra-features", type=int, default=1)
    args = parser.parse_args()
    with open("/proc/loadavg") as handle:
        print("load average:", handle.read().split()[:3])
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
            print(
                f"{scenario} dz={dz} r={r} m={args.landmarks} pilot={args.pilot_size}: rel mse x {np.round(rel_x, 4)} "
                f"y {np.round(rel_y, 4)}; bias/sd {np.round(std_bias, 2)}; observed mean/sd {np.round(observed, 2)}",
                flush=True,
            )


if __name__ == "__main__":
    main()
