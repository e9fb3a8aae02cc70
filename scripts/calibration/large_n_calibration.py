"""Calibration and power of the large-n routes (residual, block), with iid and serially dependent rows.

    python scripts/calibration/large_n_calibration.py null  [--method residual] [--n 20000] [--dz 1 3 6 12]
        [--scenario nonlinear single-index heavy-tails discrete-z] [--repeats 200]
    python scripts/calibration/large_n_calibration.py ar    [--n 2000 20000] [--phi 0.9 0.99] [--episode 100 1000]
    python scripts/calibration/large_n_calibration.py power [--dependence 0.05] [--repeats 50]

--method residual (default): focus_rs.large_n.residual_test; block: kci_test(..., large_n="block")
(the exact test at n <= 5000); exact: the exact kci_test on all rows.
null:  rejection rate at alpha on iid nulls: "nonlinear" is scripts/research/synthetic.ci_triple (x and y
       nonlinear in a correlated z); "single-index" makes x and y the same-shaped functions of one
       oblique direction of z (the case an axis-aligned kernel misses); "heavy-tails" adds
       Student-t(3) noise and a Student-t(3) z; "discrete-z" rounds z to 5 levels per column.
ar:    the same null laid out in time: within each episode z, and the noises of x and y, follow
       AR(1) processes with coefficient phi (rows are consecutive time steps); --method exact at
       n = 2000 is what discover_structure does at n <= max_samples.
power: y += dependence * sin(2 x) at each --n (--method exact --n 2000 for the exact test's power).
Every rate is printed with its Clopper-Pearson 95% interval (scipy.stats.binomtest).
Seeds: problem r of a cell uses Generator(PCG64([seed, tag, n, dz, r])).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from scipy.stats import binomtest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "research"))
import focus_rs
import synthetic
from focus_rs import large_n


def load_average() -> list[str]:
    """The 1, 5 and 15 minute load averages (other processes share the CPU)."""
    with open("/proc/loadavg") as handle:
        return handle.read().split()[:3]


def interval(k: int, r: int) -> str:
    ci = binomtest(k, r).proportion_ci(0.95, method="exact")
    return f"{k / r:.3f} [{ci.low:.3f}, {ci.high:.3f}]"


def ar_noise(rng: np.random.Generator, n: int, d: int, phi: float, episode: int) -> np.ndarray:
    """(n, d) stationary AR(1) columns with unit variance, restarted at every episode start."""
    e = rng.standard_normal((n, d))
    out = np.empty((n, d))
    scale = np.sqrt(1.0 - phi * phi)
    for t in range(n):
        if t % episode == 0:
            out[t] = e[t]
        else:
            out[t] = phi * out[t - 1] + scale * e[t]
    return out


def ar_triple(rng: np.random.Generator, n: int, d_z: int, phi: float, episode: int, dependence: float = 0.0):
    """The nonlinear null of ci_triple with AR(1)-in-time z and AR(1)-in-time noises."""
    base = ar_noise(rng, n, d_z, phi, episode)
    mix = np.full((d_z, d_z), 0.5) + 0.5 * np.eye(d_z)
    z = base @ np.linalg.cholesky(mix).T
    w_x = rng.normal(size=d_z) / np.sqrt(d_z)
    w_y = rng.normal(size=d_z) / np.sqrt(d_z)
    noise = ar_noise(rng, n, 2, phi, episode)
    x = np.sin(1.5 * z @ w_x) + 0.5 * np.tanh(z[:, -1]) + 0.3 * noise[:, 0]
    y = np.cos(1.2 * z @ w_y) + 0.3 * z[:, 0] ** 2 + 0.3 * noise[:, 1] + dependence * np.sin(2.0 * x)
    return x[:, None], y[:, None], z


def scenario_triple(rng: np.random.Generator, n: int, d_z: int, scenario: str, dependence: float = 0.0):
    """One iid null (dependence 0) of the named scenario; x, y (n, 1), z (n, d_z)."""
    if scenario == "nonlinear":
        return synthetic.ci_triple(rng, n, d_z, dependence=dependence)
    if scenario == "single-index":
        z = synthetic.correlated_normal(rng, n, d_z, 0.5)
        s = z.sum(axis=1) / np.sqrt(d_z * (1 + 0.5 * (d_z - 1)))
        x = np.sin(2.0 * s) + 0.3 * rng.standard_normal(n)
        y = np.sin(2.0 * s) + 0.5 * s**2 + 0.3 * rng.standard_normal(n)
    elif scenario == "heavy-tails":
        z = rng.standard_t(3, size=(n, d_z)) / np.sqrt(3.0)
        w_x = rng.normal(size=d_z) / np.sqrt(d_z)
        w_y = rng.normal(size=d_z) / np.sqrt(d_z)
        x = np.sin(1.5 * z @ w_x) + 0.5 * np.tanh(z[:, -1]) + 0.3 * rng.standard_t(3, size=n)
        y = np.cos(1.2 * z @ w_y) + 0.3 * np.tanh(z[:, 0]) ** 2 + 0.3 * rng.standard_t(3, size=n)
    elif scenario == "discrete-z":
        z = np.round(np.clip(synthetic.correlated_normal(rng, n, d_z, 0.5), -2, 2))
        w_x = rng.normal(size=d_z) / np.sqrt(d_z)
        w_y = rng.normal(size=d_z) / np.sqrt(d_z)
        x = np.sin(1.5 * z @ w_x) + 0.5 * np.tanh(z[:, -1]) + 0.3 * rng.standard_normal(n)
        y = np.cos(1.2 * z @ w_y) + 0.3 * z[:, 0] ** 2 + 0.3 * rng.standard_normal(n)
    else:
        raise ValueError(f"unknown scenario {scenario!r}")
    y = y + dependence * np.sin(2.0 * x)
    return x[:, None], y[:, None], z


BLOCK_SIZE: int | None = None
METHOD = "residual"


def pvalue(x, y, z, n: int, seed: int) -> tuple[float, float, int]:
    """(p, autocorrelation time, batches) of the chosen route (block: the exact test at n <= 5000)."""
    if METHOD == "exact" or (METHOD == "block" and n <= 5000):
        return float(focus_rs.kci_test(x, y, z, seed=seed, large_n="subsample").pvalue), 1.0, 0
    if METHOD == "block":
        return float(focus_rs.kci_test(x, y, z, seed=seed, large_n="block", block_size=BLOCK_SIZE).pvalue), 1.0, 0
    res = large_n.residual_test(x, y, z, seed=seed, n_jobs=1)
    return res.pvalue, res.autocorr_time, res.batches


def run_cell(label: str, make, n: int, repeats: int, alpha: float) -> None:
    start = time.perf_counter()
    rejections = 0
    taus, batches = [], []
    for r in range(repeats):
        x, y, z = make(r)
        p, tau, b = pvalue(x, y, z, n, seed=r)
        rejections += p <= alpha
        taus.append(tau)
        batches.append(b)
        if (r + 1) % 10 == 0:  # partial counts, so that a cut-short run still reports
            print(f"# {label} n={n}: {rejections} of {r + 1} rejected", file=sys.stderr, flush=True)
    secs = time.perf_counter() - start
    method = "exact" if METHOD == "exact" or (METHOD == "block" and n <= 5000) else METHOD
    print(
        f"| {label} | {method} | {n} | {repeats} | {interval(rejections, repeats)} | "
        f"{np.median(taus):.1f} | {int(np.median(batches))} | {secs / repeats:.2f} |",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["null", "ar", "power"])
    parser.add_argument("--n", type=int, nargs="+", default=None)
    parser.add_argument("--dz", type=int, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--phi", type=float, nargs="+", default=[0.9, 0.99])
    parser.add_argument("--episode", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--dependence", type=float, nargs="+", default=[0.05])
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--block-size", type=int, default=None, help="rows per block (default: the route's)")
    parser.add_argument("--method", choices=["residual", "block", "exact"], default="residual")
    parser.add_argument(
        "--scenario",
        nargs="+",
        default=["nonlinear"],
        choices=["nonlinear", "single-index", "heavy-tails", "discrete-z"],
    )
    args = parser.parse_args()
    global BLOCK_SIZE, METHOD
    BLOCK_SIZE = args.block_size
    METHOD = args.method
    print(f"load average: {load_average()}")
    print(
        "| cell | route | n | repeats | rejection rate [95% CI] | median tau | median batches | s/test |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- |"
    )
    if args.mode == "null":
        for n in args.n or [20000]:
            for scenario in args.scenario:
                for dz in args.dz or [1, 3, 6, 12]:
                    tag = ["nonlinear", "single-index", "heavy-tails", "discrete-z"].index(scenario)

                    def make(r, n=n, dz=dz, scenario=scenario, tag=tag):
                        # The nonlinear cells keep their original seeds (tag 0 adds no entry).
                        key = [args.seed, 1, n, dz, r] + ([10 + tag] if tag else [])
                        rng = np.random.Generator(np.random.PCG64(key))
                        return scenario_triple(rng, n, dz, scenario)

                    run_cell(f"iid {scenario} null, dz={dz}", make, n, args.repeats, args.alpha)
    elif args.mode == "ar":
        for n in args.n or [2000, 20000]:
            for phi in args.phi:
                for episode in args.episode:
                    dz = (args.dz or [3])[0]

                    def make(r, n=n, phi=phi, episode=episode, dz=dz):
                        rng = np.random.Generator(np.random.PCG64([args.seed, 2, n, dz, r, int(phi * 1000), episode]))
                        return ar_triple(rng, n, dz, phi, episode)

                    run_cell(f"AR(1) null, phi={phi}, episode={episode}, dz={dz}", make, n, args.repeats, args.alpha)
    else:
        dz = (args.dz or [3])[0]
        for dep in args.dependence:
            for n in args.n or [2000, 20000]:

                def make(r, n=n, dep=dep):
                    rng = np.random.Generator(np.random.PCG64([args.seed, 3, n, dz, r]))
                    return synthetic.ci_triple(rng, n, dz, dependence=dep)

                run_cell(f"power, dependence={dep}, dz={dz}", make, n, args.repeats, args.alpha)


if __name__ == "__main__":
    main()
