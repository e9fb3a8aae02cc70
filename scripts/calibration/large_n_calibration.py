"""Calibration and power of the large-n routes (residual, block), with iid and serially dependent rows.

    python scripts/calibration/large_n_calibration.py null  [--method residual] [--n 20000] [--dz 1 3 6 12]
        [--scenario nonlinear single-index heavy-tails discrete-z] [--repeats 200]
    python scripts/calibration/large_n_calibration.py ar    [--n 2000 20000] [--phi 0.9 0.99] [--episode 100 1000]
        [--use-episodes]
    python scripts/calibration/large_n_calibration.py power [--dependence 0.05] [--repeats 50]
    python scripts/calibration/large_n_calibration.py mix   --cells null:nonlinear:3:20000 ar:0.9:100:2000:episodes
        power:0.03:20000 [--repeats 200]   (one repeat of each cell in turn; --interleave does the same for the
        other modes)
    (any mode) --first-repeat R: problems R .. R + repeats - 1, to continue a run cut short after R repeats

--method residual (default): focus_rs.large_n.residual_test; block: kci_test(..., large_n="block")
(the exact test at n <= 5000); exact: the exact kci_test on all rows.
null:  rejection rate at alpha on iid nulls: "nonlinear" is scripts/research/synthetic.ci_triple (x and y
       nonlinear in a correlated z); "single-index" makes x and y the same-shaped functions of one
       oblique direction of z (the case an axis-aligned kernel misses); "heavy-tails" adds
       Student-t(3) noise and a Student-t(3) z; "discrete-z" rounds z to 5 levels per column.
ar:    the same null laid out in time: within each episode z, and the noises of x and y, follow
       AR(1) processes with coefficient phi (rows are consecutive time steps); --method exact at
       n = 2000 is what discover_structure does at n <= max_samples; --use-episodes gives the residual
       route the episode starts (batches of whole episodes).
power: y += dependence * sin(2 x) at each --n (--method exact --n 2000 for the exact test's power).
Every rate is printed with its Clopper-Pearson 95% interval (scipy.stats.binomtest).
Seeds: problem r of a cell uses Generator(PCG64([seed, tag, n, dz, r])).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from scipy.stats import binomtest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "research"))
import synthetic

import focus_rs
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
# Residual-route setting overrides (--landmarks, --pilot-size, --extra-features, --x-cosines,
# --statistic, --no-z-weights).
OVERRIDES: dict[str, int | str | bool] = {}


def pvalue(x, y, z, n: int, seed: int, episode_starts=None) -> tuple[float, float, int]:
    """(p, autocorrelation time, batches) of the chosen route (block: the exact test at n <= 5000)."""
    if METHOD == "exact" or (METHOD == "block" and n <= 5000):
        return float(focus_rs.kci_test(x, y, z, seed=seed, large_n="subsample").pvalue), 1.0, 0
    if METHOD == "block":
        return float(focus_rs.kci_test(x, y, z, seed=seed, large_n="block", block_size=BLOCK_SIZE).pvalue), 1.0, 0
    res = large_n.residual_test(x, y, z, seed=seed, n_jobs=1, episode_starts=episode_starts, **OVERRIDES)
    return res.pvalue, res.autocorr_time, res.batches


@dataclass
class Cell:
    """One calibration or power cell: problem r is make(r); counts accumulate as repeats run."""

    label: str
    make: Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]
    n: int
    episode_starts: np.ndarray | None = None
    rejections: int = 0
    done: int = 0
    seconds: float = 0.0
    taus: list[float] = field(default_factory=list)
    batches: list[int] = field(default_factory=list)

    def run(self, r: int, alpha: float) -> None:
        start = time.perf_counter()
        x, y, z = self.make(r)
        p, tau, b = pvalue(x, y, z, self.n, seed=r, episode_starts=self.episode_starts)
        self.seconds += time.perf_counter() - start
        self.rejections += p <= alpha
        self.done += 1
        self.taus.append(tau)
        self.batches.append(b)

    def row(self) -> str:
        method = "exact" if METHOD == "exact" or (METHOD == "block" and self.n <= 5000) else METHOD
        return (
            f"| {self.label} | {method} | {self.n} | {self.done} | {interval(self.rejections, self.done)} | "
            f"{np.median(self.taus):.1f} | {int(np.median(self.batches))} | {self.seconds / self.done:.2f} |"
        )


def run_cells(cells: list[Cell], repeats: int, alpha: float, interleave: bool, first: int = 0) -> None:
    """Runs problems first .. first + repeats - 1 of every cell: one cell after another, or
    (interleave) one repeat of each cell in turn, so that a run cut short leaves every cell with
    about the same number of repeats. A partial count goes to stderr every 10 repeats of a cell.
    A run continued with `first` (the repeats an earlier run finished) counts the new problems
    only; the two counts add up."""
    if interleave:
        order = [(r, c) for r in range(first, first + repeats) for c in cells]
    else:
        order = [(r, c) for c in cells for r in range(first, first + repeats)]
    for r, cell in order:
        cell.run(r, alpha)
        if cell.done % 10 == 0:  # partial counts, so that a cut-short run still reports
            print(f"# {cell.row()}  load {' '.join(load_average())}", file=sys.stderr, flush=True)
        if not interleave and cell.done == repeats:
            print(cell.row(), flush=True)
    if interleave:
        for cell in cells:
            print(cell.row(), flush=True)


SCENARIOS = ["nonlinear", "single-index", "heavy-tails", "discrete-z"]


def null_cell(seed: int, n: int, dz: int, scenario: str) -> Cell:
    tag = SCENARIOS.index(scenario)

    def make(r: int):
        # The nonlinear cells keep their original seeds (tag 0 adds no entry).
        key = [seed, 1, n, dz, r] + ([10 + tag] if tag else [])
        return scenario_triple(np.random.Generator(np.random.PCG64(key)), n, dz, scenario)

    return Cell(f"iid {scenario} null, dz={dz}", make, n)


def ar_cell(seed: int, n: int, dz: int, phi: float, episode: int, use_episodes: bool) -> Cell:
    def make(r: int):
        rng = np.random.Generator(np.random.PCG64([seed, 2, n, dz, r, int(phi * 1000), episode]))
        return ar_triple(rng, n, dz, phi, episode)

    label = f"AR(1) null, phi={phi}, episode={episode}, dz={dz}" + (", episode_starts given" if use_episodes else "")
    return Cell(label, make, n, np.arange(0, n, episode) if use_episodes else None)


def power_cell(seed: int, n: int, dz: int, dependence: float) -> Cell:
    def make(r: int):
        rng = np.random.Generator(np.random.PCG64([seed, 3, n, dz, r]))
        return synthetic.ci_triple(rng, n, dz, dependence=dependence)

    return Cell(f"power, dependence={dependence}, dz={dz}", make, n)


def parse_cell(spec: str, seed: int) -> Cell:
    """mix mode: null:SCENARIO:DZ:N, ar:PHI:EPISODE:N[:episodes] (dz 3) or power:DEPENDENCE:N (dz 3)."""
    kind, *parts = spec.split(":")
    if kind == "null":
        return null_cell(seed, int(parts[2]), int(parts[1]), parts[0])
    if kind == "ar":
        return ar_cell(seed, int(parts[2]), 3, float(parts[0]), int(parts[1]), parts[3:] == ["episodes"])
    if kind == "power":
        return power_cell(seed, int(parts[1]), 3, float(parts[0]))
    raise ValueError(f"unknown cell {spec!r}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["null", "ar", "power", "mix"])
    parser.add_argument("--cells", nargs="+", default=[], help="mix: the cells, e.g. null:nonlinear:3:20000")
    parser.add_argument("--interleave", action="store_true", help="one repeat of each cell in turn")
    parser.add_argument("--n", type=int, nargs="+", default=None)
    parser.add_argument("--dz", type=int, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument(
        "--first-repeat", type=int, default=0, help="first problem index (continue an earlier run's counts)"
    )
    parser.add_argument("--phi", type=float, nargs="+", default=[0.9, 0.99])
    parser.add_argument("--episode", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--dependence", type=float, nargs="+", default=[0.05])
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--block-size", type=int, default=None, help="rows per block (default: the route's)")
    parser.add_argument("--method", choices=["residual", "block", "exact"], default="residual")
    parser.add_argument("--use-episodes", action="store_true", help="ar: pass the episode starts to the residual route")
    parser.add_argument("--landmarks", type=int, default=None, help="residual route: Nystrom landmarks")
    parser.add_argument("--pilot-size", type=int, default=None, help="residual route: GP pilot rows")
    parser.add_argument(
        "--extra-features", type=int, default=None, help="residual route: random Fourier features per side"
    )
    parser.add_argument("--x-cosines", type=int, default=None, help="residual route: cos(s u) features of x")
    parser.add_argument(
        "--statistic", choices=large_n.RESIDUAL_STATISTICS, default=None, help="residual route: batch statistic"
    )
    parser.add_argument("--no-z-weights", action="store_true", help="residual route: the unweighted products only")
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
    if args.landmarks is not None:
        OVERRIDES["landmarks"] = args.landmarks
    if args.pilot_size is not None:
        OVERRIDES["pilot_size"] = args.pilot_size
    if args.extra_features is not None:
        OVERRIDES["extra_features"] = args.extra_features
    if args.x_cosines is not None:
        OVERRIDES["x_cosines"] = args.x_cosines
    if args.statistic is not None:
        OVERRIDES["statistic"] = args.statistic
    if args.no_z_weights:
        OVERRIDES["z_weights"] = False
    print(f"load average: {load_average()}")
    print(
        "| cell | route | n | repeats | rejection rate [95% CI] | median tau | median batches | s/test |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- |"
    )
    if args.mode == "null":
        cells = [
            null_cell(args.seed, n, dz, scenario)
            for n in args.n or [20000]
            for scenario in args.scenario
            for dz in args.dz or [1, 3, 6, 12]
        ]
    elif args.mode == "ar":
        cells = [
            ar_cell(args.seed, n, (args.dz or [3])[0], phi, episode, args.use_episodes)
            for n in args.n or [2000, 20000]
            for phi in args.phi
            for episode in args.episode
        ]
    elif args.mode == "power":
        dz = (args.dz or [3])[0]
        cells = [power_cell(args.seed, n, dz, dep) for dep in args.dependence for n in args.n or [2000, 20000]]
    else:
        cells = [parse_cell(spec, args.seed) for spec in args.cells]
    run_cells(cells, args.repeats, args.alpha, args.interleave or args.mode == "mix", args.first_repeat)


if __name__ == "__main__":
    main()
