"""A hard null for the conditional test: x and y depend on a 6-dimensional z only through one index.

x = sin(1.5 s) + 0.3 e, y = 2 tanh(s) + 0.3 e', s = (z_1 + ... + z_6) / sqrt(6), z ~ N(0, Toeplitz(0.5)).
x is independent of y given z, so the rejection rate at alpha should be alpha. Prints the rejection
rate at 0.05 for each kernel-width rule over seeded repeats.

    python scripts/research/calibration_single_index.py --n 1000 --repeats 12
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import focus_rs


def single_index_null(n: int, dz: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cov = 0.5 ** np.abs(np.subtract.outer(np.arange(dz), np.arange(dz)))
    z = rng.multivariate_normal(np.zeros(dz), cov, size=n)
    s = z.sum(axis=1) / np.sqrt(dz)
    x = np.sin(1.5 * s) + 0.3 * rng.standard_normal(n)
    y = 2 * np.tanh(s) + 0.3 * rng.standard_normal(n)
    return x, y, z


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--dz", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=12)
    parser.add_argument("--widths", nargs="+", default=["empirical", "gp"])
    args = parser.parse_args()
    rejections = {w: 0 for w in args.widths}
    start = time.perf_counter()
    for r in range(args.repeats):
        x, y, z = single_index_null(args.n, args.dz, np.random.default_rng([7, r]))
        for w in args.widths:
            rejections[w] += focus_rs.kci_test(x, y, z, kernel_width=w).pvalue < 0.05
    print(f"n={args.n} |z|={args.dz} repeats={args.repeats} ({time.perf_counter() - start:.0f} s)")
    for w, k in rejections.items():
        rate = k / args.repeats
        print(f"  {w:10s} rejection rate at 0.05: {rate:.3f} +- {np.sqrt(rate * (1 - rate) / args.repeats):.3f}")


if __name__ == "__main__":
    main()
