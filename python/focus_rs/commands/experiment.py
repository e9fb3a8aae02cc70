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

`focus-rs experiment ACTION --help` lists an action's flags; bad counts and flag combinations are
refused before the spec is read.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import tyro

from focus_rs.cli import GeneratedCommand, UsageError


@dataclass
class ExperimentRunConfig:
    """Run the missing and stale cells of SPEC.toml (resumable; local worker processes or Ray).

    Attributes:
        spec: the experiment spec (TOML), e.g. experiments/table2.toml.
        workers: cells run at once on local worker processes (each pinned to one BLAS/torch thread).
        backend: where cells run: "local" (worker processes on this machine) or "ray" (one Ray task a cell).
        address: the Ray cluster to connect to (--backend ray; None: a local Ray instance).
        only_stale: rerun only the cells whose result is stale (other settings or code); missing
            cells are left alone.
        results: the results root; files go to <results>/<experiment>/<cell>.json.
        runs: the run directories' root; a cell runs in <runs>/<experiment>/<cell>.
    """

    spec: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="SPEC.toml")]
    workers: int = 1
    backend: Literal["local", "ray"] = "local"
    address: Annotated[str | None, tyro.conf.arg(metavar="ADDR")] = None
    only_stale: bool = False
    results: Annotated[str, tyro.conf.arg(metavar="DIR")] = "results"
    runs: Annotated[str, tyro.conf.arg(metavar="DIR")] = "runs/experiments"

    def check(self) -> None:
        """Refuse bad flags, naming them, before the spec is read."""
        require_counts(self, {"workers": 1})
        if self.backend not in ("local", "ray"):
            raise UsageError(f"--backend must be local or ray, got {self.backend!r}")
        if self.address is not None and self.backend != "ray":
            raise UsageError("--address applies to --backend ray only (the local backend has no cluster)")


@dataclass
class ExperimentReportConfig:
    """Tables (markdown, CSV) with rliable intervals, and figures, from a results folder alone.

    Attributes:
        results_dir: one experiment's results folder (results/table2) or a folder of them (results).
        out: where the tables and figures go (None: <experiment folder>/report).
        reps: bootstrap replications of every interval.
        seed: seed of the bootstrap.
        readme: a markdown file (README.md) whose blocks between <!-- report:NAME --> and
            <!-- /report:NAME --> are replaced by experiment NAME's summary table; the rest of
            the file is kept as it is.
    """

    results_dir: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="RESULTS_DIR")]
    out: Annotated[str | None, tyro.conf.arg(metavar="DIR")] = None
    reps: int = 2000
    seed: int = 0
    readme: Annotated[str | None, tyro.conf.arg(metavar="FILE")] = None

    def check(self) -> None:
        """Refuse bad flags, naming them, before any result is read."""
        # Fewer replications than this give intervals from a handful of resamples.
        require_counts(self, {"reps": 10})


@dataclass
class ExperimentVerifyConfig:
    """Rerun a few cells stale by code alone; link the code hashes when they reproduce bit for bit.

    Attributes:
        spec: the experiment spec (TOML) whose stale results are checked.
        cells: cells rerun per group of results (one scope, one stored code hash).
        epochs: epochs of each policy rerun (the first ones of the stored run).
        workers: reruns at once on local worker processes.
        results: the results root.
        runs: the run directories' root; reruns go to <runs>/verify/<experiment>/<cell>.
    """

    spec: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="SPEC.toml")]
    cells: int = 2
    epochs: int = 2
    workers: int = 1
    results: Annotated[str, tyro.conf.arg(metavar="DIR")] = "results"
    runs: Annotated[str, tyro.conf.arg(metavar="DIR")] = "runs/experiments"

    def check(self) -> None:
        """Refuse bad flags, naming them, before the spec is read."""
        require_counts(self, {"cells": 1, "epochs": 1, "workers": 1})


ACTIONS: dict[str, type] = {
    "run": ExperimentRunConfig,
    "report": ExperimentReportConfig,
    "verify": ExperimentVerifyConfig,
}


def require_counts(config: Any, least: Mapping[str, int]) -> None:
    """A UsageError naming the first flag whose value is not an int of at least its bound."""
    for name, bound in least.items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < bound:
            raise UsageError(f"--{name.replace('_', '-')} must be an int >= {bound}, got {value!r}")


def _print_line(line: str) -> None:
    # Flushed at once: a long run's progress must reach a log file or a pipe as it happens.
    print(line, flush=True)


def _cell_places(config: ExperimentRunConfig | ExperimentVerifyConfig) -> dict[str, Any]:
    """What `run_experiment` and `verify_experiment` share: the worker count, the results and run
    directories' roots, and the progress log."""
    return {"workers": config.workers, "results_dir": config.results, "runs_dir": config.runs, "log": _print_line}


def run_command(config: ExperimentRunConfig) -> int:
    """Run a spec; exit code 0 when every selected cell finished, 1 when some failed.

    A bad flag raises UsageError, a bad spec SpecError (`focus-rs` turns both into one line, exit code 2).
    """
    from focus_rs.experiments import load_spec, run_experiment

    config.check()
    spec = load_spec(config.spec)
    summary = run_experiment(
        spec, backend=config.backend, address=config.address, only_stale=config.only_stale, **_cell_places(config)
    )
    print(f"{spec.name}: {len(summary.ran)} ran, {len(summary.skipped)} skipped, {len(summary.failed)} failed")
    return 1 if summary.failed else 0


def verify_command(config: ExperimentVerifyConfig) -> int:
    """Verify; exit code 0 when every group was linked (or none needed it), 1 when a rerun
    differed or failed. A bad flag raises UsageError, a bad spec SpecError."""
    from focus_rs.experiments import load_spec
    from focus_rs.experiments.verify import verify_experiment

    config.check()
    groups = verify_experiment(load_spec(config.spec), cells=config.cells, epochs=config.epochs, **_cell_places(config))
    return 0 if all(group.linked for group in groups) else 1


def report_command(config: ExperimentReportConfig) -> int:
    """Write the report; flags (mixed code versions or settings) are printed to stderr."""
    import sys

    from focus_rs.experiments import write_report

    config.check()
    files = write_report(config.results_dir, config.out, reps=config.reps, seed=config.seed, readme=config.readme)
    for path in [*files.markdown, *files.csv, *files.figures]:
        print(f"wrote {path}")
    if config.readme is not None:
        missing = sorted(set(files.summaries) - set(files.readme_blocks))
        if files.readme_blocks:
            print(f"updated {config.readme}: {', '.join(files.readme_blocks)}")
        if missing:
            print(f"{config.readme} has no block for {', '.join(missing)} (<!-- report:NAME -->)", file=sys.stderr)
    for flag in files.flags:
        print(f"flagged: {flag}", file=sys.stderr)
    return 0


def execute(config: Any) -> int:
    """Entry point of `focus-rs experiment ACTION ...`: the action of the parsed config."""
    if isinstance(config, ExperimentRunConfig):
        return run_command(config)
    if isinstance(config, ExperimentVerifyConfig):
        return verify_command(config)
    if isinstance(config, ExperimentReportConfig):
        return report_command(config)
    raise TypeError(f"experiment: no action takes a {type(config).__name__}; expected one of {', '.join(ACTIONS)}")


COMMAND = GeneratedCommand(
    name="experiment",
    help="run a paper table's spec (resumable, local or Ray) and report its results",
    configs=ACTIONS,
    execute=execute,
    description=__doc__,
)
