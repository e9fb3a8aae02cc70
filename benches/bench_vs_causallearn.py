"""focus-rs against causal-learn 0.1.4.8 on the same seeded data: wall time and peak memory.

Cases (reference widths = causal-learn's "empirical" rule unless said otherwise):
- one conditional KCI test, |z| = 6, n in {500, 1000, 2000}: causal-learn `KCI_CInd` and
  `focus_rs.kci_test(kernel_width="empirical")` (the fast path: Cholesky solve, no
  eigendecomposition);
- the FOCUS 7 x 6 temporal sweep (6 states, 1 action, 42 tests) at n = 2000 and n = 5000 with
  `focus_rs.discover_structure`, with reference widths and with the calibrated widths ("gp"),
  compared with ONE causal-learn conditional test at n = 2000; at n = 5000 also the default
  route for more rows than `max_samples` (3 seeded subsamples of 2000 and a majority vote).

Each case runs in its own subprocess (fresh interpreter, `resource.getrusage` max RSS: tracemalloc
cannot see Rust allocations; "+MiB" is the growth beyond the imports and the data), `--repeats` times; the table shows the median time. causal-learn's
BLAS is pinned to one thread (threadpoolctl) and a single focus-rs test runs on one thread
(`n_jobs=1`), except in the two "2" cases at the largest n: causal-learn with 2 BLAS threads and
`kci_test(n_jobs=2)` (the test's independent blocks on both cores; same p-value to the bit), both
compared with the one-thread causal-learn test as the issue's goal is stated. focus-rs sweeps use
`--n-jobs` worker threads.

    python benches/bench_vs_causallearn.py            # everything, 3 repeats (a few minutes)
    python benches/bench_vs_causallearn.py --quick    # skip n = 5000 and the gp sweep
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass

for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402  (after the thread pinning above)


@dataclass
class BenchConfig:
    """Options of the benchmark.

    Attributes:
        repeats: timed runs per case (the median is reported; >= 3 for the README).
        seed: seed of the data.
        n_jobs: worker threads of the focus-rs sweeps (None: all cores).
        single_sizes: n of the single conditional test.
        sweep_sizes: n of the 7 x 6 sweep.
        gp_sweep: also time the sweep with the calibrated (GP-learned) widths at n = 2000.
        json_out: also write the rows as JSON here.
        case_budget_s: stop repeating a case once its runs took this long (the row then says how
            many runs it has), so a slow core cannot stall the benchmark for long.
    """

    repeats: int = 3
    seed: int = 0
    n_jobs: int | None = None
    single_sizes: tuple[int, ...] = (500, 1000, 2000)
    sweep_sizes: tuple[int, ...] = (2000, 5000)
    gp_sweep: bool = True
    json_out: str | None = None
    case_budget_s: float = 90.0


def conditional_data(n: int, d_z: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y (n x 1) depending nonlinearly on a correlated z (n x d_z); x independent of y given z."""
    rng = np.random.default_rng(seed)
    cov = 0.5 ** np.abs(np.subtract.outer(np.arange(d_z), np.arange(d_z)))
    z = rng.standard_normal((n, d_z)) @ np.linalg.cholesky(cov).T
    x = np.tanh(z[:, :3].sum(axis=1, keepdims=True)) + 0.3 * rng.standard_normal((n, 1))
    y = np.sin(z[:, 2:5].sum(axis=1, keepdims=True)) + 0.3 * rng.standard_normal((n, 1))
    return x, y, z


def sweep_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Toy-Car-sized transition set: 6 states, 1 action (policy depends on the state)."""
    rng = np.random.default_rng(seed)
    states = rng.standard_normal((n, 6))
    states[:, 1] += 0.5 * states[:, 0]
    actions = np.tanh(states[:, :1] - 0.5 * states[:, 4:5]) + 0.5 * rng.standard_normal((n, 1))
    dt = 0.1
    next_states = np.column_stack(
        [
            states[:, 0] + dt * states[:, 2],
            states[:, 1] + dt * states[:, 3],
            0.9 * states[:, 2] + dt * np.cos(states[:, 4]) * actions[:, 0],
            0.9 * states[:, 3] + dt * np.sin(states[:, 4]) * actions[:, 0],
            states[:, 4] + 0.3 * np.tanh(actions[:, 0]),
            0.8 * states[:, 5] + 0.2 * np.sin(states[:, 1]),
        ]
    ) + 0.05 * rng.standard_normal((n, 6))
    return states, actions, next_states


def run_case(case: dict, repeats: int, seed: int, n_jobs: int | None, budget_s: float) -> dict:
    """Runs one case in this process and returns times and peak RSS."""
    kind, n = case["kind"], case["n"]
    if kind == "causallearn":
        from causallearn.utils.KCI.KCI import KCI_CInd
        from threadpoolctl import threadpool_limits

        x, y, z = conditional_data(n, 6, seed)

        blas_threads = case.get("threads", 1)

        def once():
            with threadpool_limits(limits=blas_threads):
                return KCI_CInd().compute_pvalue(x, y, z)[0]

    elif kind == "focus_single":
        import focus_rs

        x, y, z = conditional_data(n, 6, seed)

        def once():
            return focus_rs.kci_test(x, y, z, kernel_width=case["width"], n_jobs=case.get("threads", 1)).pvalue

    elif kind == "focus_sweep":
        import focus_rs

        states, actions, next_states = sweep_data(n, seed)

        def once():
            structure = focus_rs.discover_structure(
                states,
                actions,
                next_states,
                kernel_width=case["width"],
                max_samples=case.get("max_samples", n),
                repeats=case.get("repeats", 1),
                n_jobs=n_jobs,
            )
            return int(structure.mask.sum())

    else:
        raise ValueError(f"unknown case kind {kind!r}")
    # Peak RSS so far: interpreter, imports and data; the table reports the growth beyond it.
    setup_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = once()
        times.append(time.perf_counter() - start)
        if sum(times) > budget_s:
            break
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {
        **case,
        "times": times,
        "peak_mib": peak_kib / 1024,
        "growth_mib": (peak_kib - setup_kib) / 1024,
        "result": float(result),
    }


def run_in_subprocess(case: dict, config: BenchConfig) -> dict:
    command = [
        sys.executable, __file__, "--worker", json.dumps(case),
        "--repeats", str(config.repeats), "--seed", str(config.seed), "--case-budget", str(config.case_budget_s),
    ]
    if config.n_jobs is not None:
        command += ["--n-jobs", str(config.n_jobs)]
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        raise RuntimeError(f"case {case} failed:\n{completed.stderr}")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def build_cases(config: BenchConfig) -> list[dict]:
    cases: list[dict] = []
    for n in config.single_sizes:
        cases.append({"name": f"causal-learn KCI_CInd, |z|=6, n={n}", "kind": "causallearn", "n": n})
        cases.append(
            {"name": f"focus-rs kci_test, |z|=6, n={n}", "kind": "focus_single", "n": n, "width": "empirical",
             "vs": f"causal-learn KCI_CInd, |z|=6, n={n}"}
        )
    # Both cores: focus-rs splits one test into independent blocks, causal-learn's BLAS threads.
    n = max(config.single_sizes)
    cases.append({"name": f"causal-learn KCI_CInd, |z|=6, n={n}, 2 BLAS thr", "kind": "causallearn", "n": n,
                  "threads": 2})
    cases.append(
        {"name": f"focus-rs kci_test, |z|=6, n={n}, n_jobs=2", "kind": "focus_single", "n": n, "width": "empirical",
         "threads": 2, "vs": f"causal-learn KCI_CInd, |z|=6, n={n}"}
    )
    for n in config.sweep_sizes:
        cases.append(
            {"name": f"focus-rs 7x6 sweep, empirical, n={n}", "kind": "focus_sweep", "n": n, "width": "empirical",
             "vs": "causal-learn KCI_CInd, |z|=6, n=2000"}
        )
        if n > 2000:
            # What discover_structure does by default on more rows: seeded subsamples and a vote.
            cases.append(
                {"name": f"focus-rs 7x6 sweep, empirical, n={n}, 3 x 2000 vote", "kind": "focus_sweep", "n": n,
                 "width": "empirical", "max_samples": 2000, "repeats": 3, "vs": "causal-learn KCI_CInd, |z|=6, n=2000"}
            )
    if config.gp_sweep:
        cases.append(
            {"name": "focus-rs 7x6 sweep, gp (calibrated), n=2000", "kind": "focus_sweep", "n": 2000, "width": "gp",
             "vs": "causal-learn KCI_CInd, |z|=6, n=2000"}
        )
    return cases


def print_table(rows: list[dict]) -> None:
    by_name = {row["name"]: row for row in rows}
    header = (
        f"{'case':56s} {'runs':>4s} {'median s':>10s} {'min s':>8s} {'peak MiB':>9s} {'+MiB':>7s} "
        f"{'vs causal-learn':>28s}"
    )
    print(header)
    print("-" * len(header))
    for row in rows:
        median = statistics.median(row["times"])
        ratio = ""
        reference = by_name.get(row.get("vs", ""))
        if reference is not None:
            ref_median = statistics.median(reference["times"])
            ratio = f"{ref_median / median:.1f}x faster" if median < ref_median else f"{median / ref_median:.2f}x slower"
            ratio += "" if row["n"] == reference["n"] else " (vs 1 test n=2000)"
        print(
            f"{row['name']:56s} {len(row['times']):4d} {median:10.3f} {min(row['times']):8.3f} {row['peak_mib']:9.0f} "
            f"{row['growth_mib']:7.0f} {ratio:>28s}"
        )
    print("peak MiB: max RSS of the case's process; +MiB: growth beyond its imports and data.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=BenchConfig.repeats)
    parser.add_argument("--seed", type=int, default=BenchConfig.seed)
    parser.add_argument("--n-jobs", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="skip n = 5000 and the gp sweep")
    parser.add_argument("--json-out", default=None)
    parser.add_argument("--case-budget", type=float, default=BenchConfig.case_budget_s, help="seconds per case")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(run_case(json.loads(args.worker), args.repeats, args.seed, args.n_jobs, args.case_budget)))
        return 0
    config = BenchConfig(
        repeats=args.repeats, seed=args.seed, n_jobs=args.n_jobs, json_out=args.json_out, case_budget_s=args.case_budget
    )
    if args.quick:
        config.sweep_sizes, config.gp_sweep = (2000,), False
    import focus_rs

    print(
        f"focus-rs {focus_rs.__version__}; {os.cpu_count()} cores; sweep n_jobs={config.n_jobs or 'all'}; "
        f"{config.repeats} repeats; causal-learn on 1 BLAS thread; load average {os.getloadavg()[0]:.1f}"
    )
    rows = []
    for case in build_cases(config):
        row = run_in_subprocess(case, config)
        rows.append(row)
        print(f"  done: {row['name']}: {[round(t, 3) for t in row['times']]}", file=sys.stderr, flush=True)
    print_table(rows)
    if config.json_out:
        with open(config.json_out, "w", encoding="utf-8") as handle:
            json.dump(rows, handle, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
