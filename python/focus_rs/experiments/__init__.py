"""Reproducible experiments: one spec per paper table, run cell by cell, resumable, locally or on Ray.

- `load_spec(path)`: a TOML spec (methods x datasets x seeds, overrides, preset), strictly validated.
- `run_experiment(spec, workers=..., backend="local" | "ray")`: runs the cells whose result file
  is missing or stale; each finished cell writes ``results/<name>/<cell>.json``.
- `write_report(results_dir, out)`: tables (markdown, CSV) with rliable intervals and figures.
- `verify_experiment(spec, cells=..., epochs=...)`: reruns a few results stale by code alone and,
  on a bit-for-bit match, links the stored and the running code hash (``equivalences.json``).

Command line: ``focus-rs experiment run SPEC.toml`` / ``report RESULTS_DIR`` / ``verify SPEC.toml``.
Needs the `rl` extra; the report needs the `experiments` extra (rliable), Ray the `distributed` one.
"""

from focus_rs.experiments.cells import Cell, cell_plan, expand_cells, fingerprint
from focus_rs.experiments.report import write_report
from focus_rs.experiments.results import code_version, read_result, read_results, result_status
from focus_rs.experiments.runner import RunSummary, plan_cells, run_experiment
from focus_rs.experiments.spec import (
    POLICY_METHODS,
    STRUCTURE_METHODS,
    ExperimentSpec,
    SpecError,
    load_spec,
    parse_spec,
)
from focus_rs.experiments.verify import VerifyGroup, verify_experiment

__all__ = [
    "POLICY_METHODS",
    "STRUCTURE_METHODS",
    "Cell",
    "ExperimentSpec",
    "RunSummary",
    "SpecError",
    "VerifyGroup",
    "cell_plan",
    "code_version",
    "expand_cells",
    "fingerprint",
    "load_spec",
    "parse_spec",
    "plan_cells",
    "read_result",
    "read_results",
    "result_status",
    "run_experiment",
    "verify_experiment",
    "write_report",
]
