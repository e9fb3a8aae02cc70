"""The large-n CI tests side by side on the same seeded data: null rejection, power and seconds per test.

    python benches/bench_large_n_peers.py [--n 2000 20000] [--dz 6] [--repeats R] [--power-repeats R]
        [--dependence 0.05] [--methods residual exact-subsample vote rcit rcot rcot-500 fastkci]
        [--time-n 100000] [--time-repeats 3] [--cpu-budget 90] [--workers 1] [--json-out FILE]

Methods (every test one thread: OMP/MKL/OPENBLAS = 1, n_jobs = 1, joblib's sequential backend):
- residual: `focus_rs.kci_test(x, y, z, large_n="residual")`, every row;
- exact-subsample: the exact `focus_rs.kci_test` on one seeded subsample of --subsample rows (all rows
  when n is smaller);
- vote: the exact test on --votes seeded subsamples of --subsample rows, rejecting when more than half
  of the votes reject (what discover_structure's `max_samples`/`repeats` vote does for one test);
  at n <= --subsample every vote would see the same rows, so it is not run there;
- rcit, rcot, rcot-500: causal-learn's `CIT(data, "rcit")` with its defaults (RCIT: 100 z-features,
  5 x/y features, Lindsay-Pilla-Basak null), with `rcit=False` (RCoT), and RCoT with `num_f=500`;
- fastkci: causal-learn's `CIT(data, "fastkci")` with its defaults (10 Gaussian-mixture partitions of
  z, 8 repetitions), only up to --fastkci-max-n rows: it fits a scikit-learn GP per partition, about
  30 s of CPU per test at 2000 rows, so 20,000 rows would take tens of minutes per test.
causal-learn is imported lazily; a method whose module is missing is skipped with the reason printed.

Data: the nonlinear null of scripts/calibration/large_n_calibration.py (scripts/research/synthetic.ci_triple,
x and y nonlinear in a correlated z of --dz columns), problem r of the null cell at n drawn from
Generator(PCG64([seed, 1, n, dz, r])) and of the power cell (y += dependence * sin(2 x)) from
PCG64([seed, 3, n, dz, r]): the calibration script's own cells, so the residual rows here repeat its
numbers. Every method sees the same problems. Seeds of the methods: focus-rs gets seed=r; the
subsample of vote v is drawn from PCG64([seed, 4, n, r, v]) (exact-subsample uses v = 0); causal-learn
draws from NumPy's global generator (it takes no seed), which is reseeded with [seed, 5, n, r] before
each of its tests so that its p-values repeat.

Rates at --alpha with Clopper-Pearson 95% intervals (scipy.stats.binomtest). Seconds: the median over
the method's tests at that n of the process CPU time (time.process_time: what one thread costs,
robust to other jobs on the machine) and of the wall time; the ratio is CPU seconds against the
residual route's at the same n. --time-n adds seconds-only rows (3 null problems each) for the
methods that finish there in seconds. A (method, n, null/power) cell stops repeating once its CPU
time passes --cpu-budget seconds (0: no limit); the row shows how many repeats it ran, always the
first ones, so each count is reproducible given the repeats shown. --workers runs cells in parallel
processes (CPU seconds stay comparable; wall seconds then include the contention).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any

for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402  (after the thread pinning above)

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "scripts", "research"))
sys.path.insert(0, os.path.join(ROOT, "scripts", "calibration"))

import synthetic  # noqa: E402
from large_n_calibration import interval, load_average  # noqa: E402  (Clopper-Pearson rates, /proc/loadavg)

METHODS = ("residual", "exact-subsample", "vote", "rcit", "rcot", "rcot-500", "fastkci")
# Seconds-only rows at --time-n: the methods whose cost per test stays at seconds there.
TIME_METHODS = ("residual", "exact-subsample", "rcit", "rcot", "rcot-500")
# The causal-learn CIT keyword arguments of each peer (the "rcit" method name covers RCIT and RCoT).
CAUSAL_LEARN_METHODS: dict[str, dict[str, Any]] = {
    "rcit": {},
    "rcot": {"rcit": False},
    "rcot-500": {"rcit": False, "num_f": 500},
}


def missing_reason(method: str) -> str | None:
    """Why a method cannot run in this environment, or None when it can."""
    if method in CAUSAL_LEARN_METHODS or method == "fastkci":
        if importlib.util.find_spec("causallearn") is None:
            return "causal-learn is not installed (pip install causal-learn==0.1.4.8)"
        if method == "fastkci" and importlib.util.find_spec("causallearn.utils.FastKCI") is None:
            return "this causal-learn has no causallearn.utils.FastKCI"
    return None


def problem(seed: int, kind: str, n: int, dz: int, r: int, dependence: float):
    """Problem r of a cell: the calibration script's nonlinear null (kind "null") or its power cell."""
    tag = 1 if kind != "power" else 3
    rng = np.random.Generator(np.random.PCG64([seed, tag, n, dz, r]))
    return synthetic.ci_triple(rng, n, dz, dependence=dependence if kind == "power" else 0.0)


def subsample_rows(seed: int, n: int, r: int, vote: int, size: int) -> np.ndarray:
    rng = np.random.Generator(np.random.PCG64([seed, 4, n, r, vote]))
    return np.sort(rng.choice(n, size=size, replace=False))


def exact_pvalue(x, y, z, r: int) -> float:
    import focus_rs

    return float(focus_rs.kci_test(x, y, z, seed=r, n_jobs=1, large_n="subsample").pvalue)


def run_test(method: str, x, y, z, *, seed: int, n: int, r: int, cfg: dict[str, Any]) -> tuple[bool, float]:
    """(rejected at alpha, the p-value or, for the vote, the fraction of rejecting votes)."""
    alpha = cfg["alpha"]
    if method == "residual":
        import focus_rs

        p = float(focus_rs.kci_test(x, y, z, seed=r, n_jobs=1, large_n="residual").pvalue)
        return p <= alpha, p
    if method == "exact-subsample":
        if n > cfg["subsample"]:
            rows = subsample_rows(seed, n, r, 0, cfg["subsample"])
            x, y, z = x[rows], y[rows], z[rows]
        p = exact_pvalue(x, y, z, r)
        return p <= alpha, p
    if method == "vote":
        votes = 0
        for v in range(cfg["votes"]):
            rows = subsample_rows(seed, n, r, v, cfg["subsample"])
            votes += exact_pvalue(x[rows], y[rows], z[rows], r) <= alpha
        return 2 * votes > cfg["votes"], votes / cfg["votes"]
    from causallearn.utils.cit import CIT
    from joblib import parallel_config

    # causal-learn takes no seed: its random features and partitions come from NumPy's global generator.
    np.random.seed([seed, 5, n, r])
    data = np.hstack([x, y, z])
    conditioning = list(range(2, data.shape[1]))
    kwargs = CAUSAL_LEARN_METHODS.get(method, {})
    # FastKCI asks joblib for all cores; the sequential backend keeps it on one, like every other method.
    with parallel_config(backend="sequential"):
        p = float(CIT(data, "fastkci" if method == "fastkci" else "rcit", **kwargs)(0, 1, conditioning))
    return p <= alpha, p


@dataclass
class Cell:
    method: str
    n: int
    kind: str  # "null", "power" or "time" (null problems, seconds only)
    repeats: int
    rejections: int = 0
    done: int = 0
    values: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)


def import_method(method: str) -> None:
    """Import what the method calls before any timing, so that no test's seconds include an import."""
    if method in CAUSAL_LEARN_METHODS or method == "fastkci":
        import causallearn.utils.cit  # noqa: F401
        import joblib  # noqa: F401
    else:
        import focus_rs  # noqa: F401


def run_cell(cell: Cell, cfg: dict[str, Any]) -> Cell:
    import_method(cell.method)
    spent = 0.0
    for r in range(cell.repeats):
        if cfg["cpu_budget"] > 0 and spent > cfg["cpu_budget"]:
            break
        x, y, z = problem(cfg["seed"], cell.kind, cell.n, cfg["dz"], r, cfg["dependence"])
        wall, cpu = time.perf_counter(), time.process_time()
        rejected, value = run_test(cell.method, x, y, z, seed=cfg["seed"], n=cell.n, r=r, cfg=cfg)
        cell.cpu_s.append(time.process_time() - cpu)
        cell.wall_s.append(time.perf_counter() - wall)
        spent += cell.cpu_s[-1]
        cell.rejections += int(rejected)
        cell.values.append(value)
        cell.done += 1
    print(
        f"# {cell.method} n={cell.n} {cell.kind}: {cell.rejections} of {cell.done} rejected, "
        f"{np.median(cell.cpu_s):.2f} s CPU per test",
        file=sys.stderr,
        flush=True,
    )
    return cell


def plan(args: argparse.Namespace) -> tuple[list[Cell], list[str]]:
    """The cells to run and the printed reasons for what is skipped."""
    cells: list[Cell] = []
    skipped: list[str] = []
    for method in args.methods:
        reason = missing_reason(method)
        if reason:
            skipped.append(f"{method}: {reason}")
            continue
        for n in args.n:
            if method == "residual" and n < 500:
                skipped.append(f"residual at n={n}: the residual route needs at least 500 rows")
                continue
            if method == "vote" and n <= args.subsample:
                skipped.append(f"vote at n={n}: every subsample of {args.subsample} rows is all rows (= exact)")
                continue
            if method == "fastkci" and n > args.fastkci_max_n:
                skipped.append(f"fastkci at n={n}: above --fastkci-max-n {args.fastkci_max_n} (a GP fit per partition)")
                continue
            null_repeats = args.repeats if args.repeats is not None else (40 if n <= 2000 else 20)
            power_repeats = args.power_repeats if args.power_repeats is not None else max(1, null_repeats // 2)
            cells.append(Cell(method, n, "null", null_repeats))
            cells.append(Cell(method, n, "power", power_repeats))
        if method in TIME_METHODS:
            cells.extend(Cell(method, n, "time", args.time_repeats) for n in args.time_n)
    return cells, skipped


def table(cells: list[Cell]) -> list[dict[str, Any]]:
    """One row per (method, n): rates, median seconds and the CPU ratio to the residual route."""
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for cell in cells:
        row = rows.setdefault((cell.method, cell.n), {"method": cell.method, "n": cell.n, "cpu": [], "wall": []})
        row["cpu"] += cell.cpu_s
        row["wall"] += cell.wall_s
        if cell.kind != "time":
            row[cell.kind] = (cell.rejections, cell.done)
    out = []
    for (method, n), row in rows.items():
        median_cpu = float(np.median(row["cpu"])) if row["cpu"] else float("nan")
        base = rows.get(("residual", n))
        ratio = median_cpu / float(np.median(base["cpu"])) if base and base["cpu"] else None
        out.append(
            {
                "method": method,
                "n": n,
                "null": row.get("null"),
                "power": row.get("power"),
                "median_cpu_s": median_cpu,
                "median_wall_s": float(np.median(row["wall"])) if row["wall"] else float("nan"),
                "tests": len(row["cpu"]),
                "cpu_ratio_to_residual": ratio,
            }
        )
    return out


def rate(counts: tuple[int, int] | None) -> tuple[str, str]:
    if not counts or counts[1] == 0:
        return "-", "-"
    return f"{counts[0]} / {counts[1]}", interval(*counts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[2000, 20000])
    parser.add_argument("--dz", type=int, default=6)
    parser.add_argument(
        "--repeats", type=int, default=None, help="null repeats per n (default: 40 at n <= 2000, 20 above)"
    )
    parser.add_argument(
        "--power-repeats", type=int, default=None, help="power repeats per n (default: half the null's)"
    )
    parser.add_argument("--dependence", type=float, default=0.05, help="power cell: y += dependence * sin(2 x)")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--subsample", type=int, default=2000, help="rows of exact-subsample and of each vote")
    parser.add_argument("--votes", type=int, default=10)
    parser.add_argument("--fastkci-max-n", type=int, default=2000)
    parser.add_argument("--time-n", type=int, nargs="*", default=[100_000], help="seconds-only sizes (none: skip)")
    parser.add_argument("--time-repeats", type=int, default=3)
    parser.add_argument("--cpu-budget", type=float, default=90.0, help="CPU seconds per cell before it stops (0: none)")
    parser.add_argument("--workers", type=int, default=1, help="cells run in this many processes")
    parser.add_argument("--json-out", default=None, help="also write the rows and the cells as JSON here")
    args = parser.parse_args()
    for flag in ("dz", "subsample", "votes", "time_repeats", "workers"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    for flag in ("repeats", "power_repeats"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    if not 0.0 < args.alpha < 1.0:
        parser.error(f"--alpha must be in (0, 1), got {args.alpha}")
    if min(args.n + args.time_n) < 10:
        parser.error("every --n and --time-n must be at least 10 rows")

    cfg = {k: getattr(args, k) for k in ("alpha", "seed", "dz", "dependence", "subsample", "votes", "cpu_budget")}
    cells, skipped = plan(args)
    print(f"command: {' '.join([os.path.basename(sys.executable)] + sys.argv)}")
    print(f"load average before: {load_average()}")
    if importlib.util.find_spec("causallearn") is not None:
        from importlib.metadata import version

        print(f"causal-learn {version('causal-learn')}")
    for line in skipped:
        print(f"skipped: {line}")
    start = time.perf_counter()
    if args.workers == 1:
        done = [run_cell(cell, cfg) for cell in cells]
    else:
        # spawn: a forked child would inherit the parent's rayon and BLAS thread pools mid-state.
        with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
            done = list(pool.map(run_cell, cells, [cfg] * len(cells)))
    rows = table(done)
    print(
        f"\nnull: nonlinear, |z| = {args.dz}; power: dependence {args.dependence}; alpha {args.alpha}; "
        f"subsample {args.subsample} rows, {args.votes} votes\n"
    )
    print(
        "| method | n | null rejected | null rate [95% CI] | power rejected | power [95% CI] "
        "| median CPU s/test | median wall s/test | CPU ratio to residual |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for row in rows:
        null_count, null_rate = rate(row["null"])
        power_count, power_rate = rate(row["power"])
        ratio = f"{row['cpu_ratio_to_residual']:.2f}" if row["cpu_ratio_to_residual"] is not None else "-"
        print(
            f"| {row['method']} | {row['n']} | {null_count} | {null_rate} | {power_count} | {power_rate} "
            f"| {row['median_cpu_s']:.3f} | {row['median_wall_s']:.3f} | {ratio} |"
        )
    print(f"\nwall time {time.perf_counter() - start:.0f} s; load average after: {load_average()}")
    if args.json_out:
        with open(args.json_out, "w") as handle:
            json.dump({"args": vars(args), "rows": rows, "cells": [asdict(c) for c in done]}, handle, indent=1)


if __name__ == "__main__":
    main()
