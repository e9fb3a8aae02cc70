"""`focus-rs experiment run SPEC.toml` / `report RESULTS_DIR` / `verify SPEC.toml`.

`run` trains every cell (method x dataset x seed) of a spec whose result file is missing or stale,
on local worker processes or on Ray, and writes one small JSON per finished cell under
``results/<experiment>/``; run directories go to ``runs/experiments/<experiment>/<cell>`` (outside
git). Rerunning skips fresh cells and resumes interrupted ones from their last epoch checkpoint.
`report` turns a results folder into markdown and CSV tables with rliable intervals, and figures.
`verify` reruns a few cells whose results are stale by code alone for their first epochs and, when
the mask, p-values and per-epoch evaluations match bit for bit, records the running code's hash
as equivalent to the stored one (results/<experiment>/equivalences.json), so those results count
as fresh.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass


@dataclass
class ExperimentRunConfig:
    """Options of `focus-rs experiment run`.

    Attributes:
        spec: the experiment spec (TOML), e.g. experiments/table2.toml.
        workers: cells run at once on local worker processes (each pinned to one BLAS/torch thread).
        backend: "local" (worker processes on this machine) or "ray" (one Ray task per cell).
        address: the Ray cluster to connect to (ray backend; None starts a local Ray instance).
        only_stale: rerun only the cells whose result is stale (other settings or code); missing
            cells are left alone.
        results: the results root; files go to <results>/<experiment>/<cell>.json.
        runs: the run directories' root; a cell runs in <runs>/<experiment>/<cell>.
    """

    spec: str
    workers: int = 1
    backend: str = "local"
    address: str | None = None
    only_stale: bool = False
    results: str = "results"
    runs: str = "runs/experiments"


@dataclass
class ExperimentReportConfig:
    """Options of `focus-rs experiment report`.

    Attributes:
        results_dir: one experiment's results folder (results/table2) or a folder of them (results).
        out: where the tables and figures go (None: <experiment folder>/report).
        reps: bootstrap replications of every interval.
        seed: seed of the bootstrap.
    """

    results_dir: str
    out: str | None = None
    reps: int = 2000
    seed: int = 0


@dataclass
class ExperimentVerifyConfig:
    """Options of `focus-rs experiment verify`.

    Attributes:
        spec: the experiment spec (TOML) whose stale results are checked.
        cells: cells rerun per group of results (one scope, one stored code hash).
        epochs: epochs of each policy rerun (the first ones of the stored run).
        workers: reruns at once on local worker processes.
        results: the results root.
        runs: the run directories' root; reruns go to <runs>/verify/<experiment>/<cell>.
    """

    spec: str
    cells: int = 2
    epochs: int = 2
    workers: int = 1
    results: str = "results"
    runs: str = "runs/experiments"


def run_command(config: ExperimentRunConfig) -> int:
    """Run a spec; exit code 0 when every selected cell finished, 1 when some failed, 2 on a bad spec."""
    from focus_rs.experiments import SpecError, load_spec, run_experiment

    try:
        spec = load_spec(config.spec)
        summary = run_experiment(
            spec,
            workers=config.workers,
            backend=config.backend,
            address=config.address,
            only_stale=config.only_stale,
            results_dir=config.results,
            runs_dir=config.runs,
            log=lambda line: print(line, flush=True),
        )
    except (SpecError, ValueError, FileNotFoundError) as exc:
        print(f"focus-rs experiment run: error: {exc}", file=sys.stderr)
        return 2
    print(f"{spec.name}: {len(summary.ran)} ran, {len(summary.skipped)} skipped, {len(summary.failed)} failed")
    return 1 if summary.failed else 0


def verify_command(config: ExperimentVerifyConfig) -> int:
    """Verify; exit code 0 when every group was linked (or none needed it), 1 when a rerun
    differed or failed, 2 on bad options or a bad spec."""
    from focus_rs.experiments import SpecError, load_spec
    from focus_rs.experiments.verify import verify_experiment

    try:
        groups = verify_experiment(
            load_spec(config.spec),
            cells=config.cells,
            epochs=config.epochs,
            workers=config.workers,
            results_dir=config.results,
            runs_dir=config.runs,
            log=lambda line: print(line, flush=True),
        )
    except (SpecError, ValueError, FileNotFoundError) as exc:
        print(f"focus-rs experiment verify: error: {exc}", file=sys.stderr)
        return 2
    return 0 if all(group.linked for group in groups) else 1


def report_command(config: ExperimentReportConfig) -> int:
    """Write the report; flags (mixed code versions or settings) are printed to stderr."""
    from focus_rs.experiments import write_report

    try:
        files = write_report(config.results_dir, config.out, reps=config.reps, seed=config.seed)
    except (ValueError, FileNotFoundError) as exc:
        print(f"focus-rs experiment report: error: {exc}", file=sys.stderr)
        return 2
    for path in [*files.markdown, *files.csv, *files.figures]:
        print(f"wrote {path}")
    for flag in files.flags:
        print(f"flagged: {flag}", file=sys.stderr)
    return 0


def _run(args: argparse.Namespace) -> int:
    return run_command(
        ExperimentRunConfig(
            spec=args.spec,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            only_stale=args.only_stale,
            results=args.results,
            runs=args.runs,
        )
    )


def _verify(args: argparse.Namespace) -> int:
    return verify_command(
        ExperimentVerifyConfig(
            spec=args.spec,
            cells=args.cells,
            epochs=args.epochs,
            workers=args.workers,
            results=args.results,
            runs=args.runs,
        )
    )


def _report(args: argparse.Namespace) -> int:
    return report_command(
        ExperimentReportConfig(results_dir=args.results_dir, out=args.out, reps=args.reps, seed=args.seed)
    )


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `experiment run` and `experiment report`."""
    run_defaults = ExperimentRunConfig(spec="")
    report_defaults = ExperimentReportConfig(results_dir="")
    parser = subparsers.add_parser(
        "experiment",
        help="run a paper table's spec (resumable, local or Ray) and report its results",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = parser.add_subparsers(dest="experiment_action", metavar="ACTION")

    run = actions.add_parser("run", help="run the missing and stale cells of SPEC.toml")
    run.add_argument("spec", metavar="SPEC.toml", help="the experiment spec")
    run.add_argument(
        "--workers", type=int, default=run_defaults.workers, help="local worker processes (default: %(default)s)"
    )
    run.add_argument(
        "--backend",
        choices=("local", "ray"),
        default=run_defaults.backend,
        help="where cells run (default: %(default)s)",
    )
    run.add_argument(
        "--address", default=None, metavar="ADDR", help="Ray cluster address (ray backend; default: a local Ray)"
    )
    run.add_argument("--only-stale", action="store_true", help="rerun only cells whose result is stale")
    run.add_argument(
        "--results", default=run_defaults.results, metavar="DIR", help="results root (default: %(default)s)"
    )
    run.add_argument(
        "--runs", default=run_defaults.runs, metavar="DIR", help="run directories' root (default: %(default)s)"
    )
    run.set_defaults(func=_run)

    verify_defaults = ExperimentVerifyConfig(spec="")
    verify = actions.add_parser(
        "verify", help="rerun a few cells stale by code alone; link the code hashes when they reproduce bit for bit"
    )
    verify.add_argument("spec", metavar="SPEC.toml", help="the experiment spec")
    verify.add_argument(
        "--cells",
        type=int,
        default=verify_defaults.cells,
        help="cells rerun per (scope, stored code hash) group (default: %(default)s)",
    )
    verify.add_argument(
        "--epochs", type=int, default=verify_defaults.epochs, help="epochs of each policy rerun (default: %(default)s)"
    )
    verify.add_argument(
        "--workers", type=int, default=verify_defaults.workers, help="local worker processes (default: %(default)s)"
    )
    verify.add_argument(
        "--results", default=verify_defaults.results, metavar="DIR", help="results root (default: %(default)s)"
    )
    verify.add_argument(
        "--runs", default=verify_defaults.runs, metavar="DIR", help="run directories' root (default: %(default)s)"
    )
    verify.set_defaults(func=_verify)

    report = actions.add_parser("report", help="tables (markdown, CSV) and figures from a results folder")
    report.add_argument("results_dir", metavar="RESULTS_DIR", help="results/<experiment> or results")
    report.add_argument("--out", default=None, metavar="DIR", help="output folder (default: RESULTS_DIR/report)")
    report.add_argument(
        "--reps", type=int, default=report_defaults.reps, help="bootstrap replications (default: %(default)s)"
    )
    report.add_argument("--seed", type=int, default=report_defaults.seed, help="bootstrap seed (default: %(default)s)")
    report.set_defaults(func=_report)
    parser.set_defaults(func=lambda _args: (parser.print_help(), 2)[1])
