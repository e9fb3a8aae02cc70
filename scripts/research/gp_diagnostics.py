"""Diagnostics of the GP-calibrated conditional KCI test (``kernel_width="gp"``) on the
single-index null of ``calibration_single_index.py`` (x and y depend on a 6-dim z only
through one shared index s).

For each seeded repeat it prints the p-values of several variants, so the cause of the
over-rejection can be located by comparing p-value distributions:

  focus_gp / focus_emp   the shipped Rust test (``focus_rs.kci_test``) with "gp" / "empirical".
  cl20                   NumPy port of the Rust recipe (20 kernel-PCA targets, 400 fit rows).
  cl_all                 as cl20 with causal-learn's min(400, n/4) targets (eigenvectors).
  cl_fullfit             as cl20 with the GP fitted on all n rows.
  raw                    GP fitted to the raw z-scored x and y columns instead of the targets.
  cl20_index             as cl20 with z augmented by the z-scored least-squares index of the
                         leading target (what rust/src/gp.rs's ``index_feature`` does).
  oracle_s               the same GP recipe on the known index s only (1-dim z): the test with
                         a regression that can resolve the index.
  causallearn            causal-learn's own KCI_CInd(use_gp=True) (slow; --causallearn).

It also prints the in-sample fit of the x and y regressions, i.e. the share of the variance
of the true conditional means sin(1.5 s), 2 tanh(s) left in the residual R x, R y
(R = eps (Kz + eps I)^-1): an under-fitting regression leaves a function of s in both
residuals, which the test then detects as dependence.

    python scripts/research/gp_diagnostics.py --n 500 --repeats 6
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import linalg as sla

import focus_rs
from calibration_single_index import single_index_null
from synthetic import ard_kernel, center, empirical_theta, gamma_pvalue, gp_fit, kpca_targets, sqdist, zscore


def _residual_op(kz: np.ndarray, eps: float) -> np.ndarray:
    n = kz.shape[0]
    factor = sla.cho_factor(kz + eps * np.eye(n), lower=True)
    return eps * sla.cho_solve(factor, np.eye(n))


def gp_variant(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, *, targets: str, max_targets: int | None, max_fit: int, seed: int,
    index_feature: bool = False,
) -> tuple[float, list[tuple[np.ndarray, float, float]], list[np.ndarray]]:
    """Gamma p-value of a GP-calibrated KCI variant; also the fitted hyperparameters and R per side.

    targets: "kpca" (kernel-PCA targets of the centred Kx on [x, z/2] and of Ky) or "raw"
    (the z-scored x, y columns). Kx, Ky always use the empirical widths (as the Rust code).
    index_feature: append the z-scored OLS index z b of the leading target to z (per side).
    """
    x, y, z = zscore(x), zscore(y), zscore(z)
    n, d_z = z.shape
    theta = empirical_theta(n, d_z)
    kx = center(np.exp(-0.5 * theta * sqdist(np.hstack([x, 0.5 * z]))))
    ky = center(np.exp(-0.5 * theta * sqdist(y)))
    hypers, ops = [], []
    for kc, raw in ((kx, x), (ky, y)):
        t = kpca_targets(kc, max_targets) if targets == "kpca" else raw
        zside = z
        if index_feature and d_z > 1:
            beta = np.linalg.lstsq(z, t[:, 0] - t[:, 0].mean(), rcond=None)[0]
            zside = np.hstack([z, zscore((z @ beta)[:, None])])
        ls, signal, noise = gp_fit(zside, t, max_fit=max_fit, seed=seed)
        hypers.append((ls, signal / np.mean(t**2), noise / np.mean(t**2)))
        ops.append(_residual_op(ard_kernel(zside, ls, signal), noise))
    rx, ry = ops
    return gamma_pvalue(rx @ kx @ rx, ry @ ky @ ry)[0], hypers, ops


def causallearn_pvalue(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> float:
    """causal-learn's own GP-calibrated conditional KCI (use_gp=True)."""
    from causallearn.utils.KCI.KCI import KCI_CInd

    return float(KCI_CInd(use_gp=True).compute_pvalue(x, y, z)[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=500, help="samples per repeat")
    parser.add_argument("--dz", type=int, default=6, help="dimension of z")
    parser.add_argument("--repeats", type=int, default=6, help="seeded repeats (seed [7, r] as calibration_single_index.py)")
    parser.add_argument("--variants", nargs="+",
                        default=["focus_gp", "focus_emp", "cl20", "cl_all", "cl_fullfit", "raw", "cl20_index", "oracle_s"])
    parser.add_argument("--causallearn", action="store_true", help="also run causal-learn's use_gp (slow)")
    args = parser.parse_args()
    variants = list(args.variants) + (["causallearn"] if args.causallearn else [])
    pvalues: dict[str, list[float]] = {v: [] for v in variants}
    start = time.perf_counter()
    for r in range(args.repeats):
        x, y, z = single_index_null(args.n, args.dz, np.random.default_rng([7, r]))
        s = z.sum(axis=1) / np.sqrt(args.dz)
        xc, yc = x[:, None], y[:, None]
        line = []
        for v in variants:
            if v == "focus_gp":
                p = focus_rs.kci_test(x, y, z, kernel_width="gp").pvalue
            elif v == "focus_emp":
                p = focus_rs.kci_test(x, y, z, kernel_width="empirical").pvalue
            elif v == "causallearn":
                p = causallearn_pvalue(xc, yc, z)
            else:
                kw = dict(targets="kpca", max_targets=20, max_fit=400, seed=0)
                zz = z
                if v == "cl_all":
                    kw["max_targets"] = None
                elif v == "cl_fullfit":
                    kw["max_fit"] = args.n
                elif v == "raw":
                    kw["targets"] = "raw"
                elif v == "cl20_index":
                    kw["index_feature"] = True
                elif v == "oracle_s":
                    zz = s[:, None]
                p, hypers, (rx, ry) = gp_variant(xc, yc, zz, **kw)
                if v in ("cl20", "raw", "cl20_index", "oracle_s"):
                    # Share of the true conditional mean's variance left in the residual.
                    fx, fy = np.sin(1.5 * s), 2 * np.tanh(s)
                    left_x = np.var(rx @ (fx - fx.mean())) / np.var(fx)
                    left_y = np.var(ry @ (fy - fy.mean())) / np.var(fy)
                    hx, hy = hypers
                    print(f"  r={r} {v:10s} x: ls {np.round(hx[0], 2)} noise/var {hx[2]:.3f} left {left_x:.3f} | "
                          f"y: ls {np.round(hy[0], 2)} noise/var {hy[2]:.3f} left {left_y:.3f}")
            pvalues[v].append(p)
            line.append(f"{v}={p:.2g}")
        print(f"r={r} " + " ".join(line), flush=True)
    print(f"n={args.n} |z|={args.dz} repeats={args.repeats} ({time.perf_counter() - start:.0f} s)")
    for v, ps in pvalues.items():
        ps = np.asarray(ps)
        print(f"  {v:12s} reject@0.05 {np.mean(ps < 0.05):.2f}  median p {np.median(ps):.3g}")


if __name__ == "__main__":
    main()
