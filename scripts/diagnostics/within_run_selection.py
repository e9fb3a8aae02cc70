"""Would the model-based criterion pick a better epoch than the last? Read from each run's metrics.csv.

The training loop logs `model_based_return` of each epoch's policy (``model_return``: 1000 evenly
spaced dataset starts, 20 steps in the elites' mean prediction; no environment) beside the real
evaluation (``eval_normalized_mean``). For every policy result file given (or every one in the
results directories given) whose run directory holds ``metrics.csv``, this prints the Spearman
correlation over epochs of the two, the epoch whose policy the criterion would keep (its maximum)
with that epoch's real score, the final epoch's score and the peak. Nothing is recomputed.

Usage:
    python scripts/diagnostics/within_run_selection.py results/table2 [--runs ROOT]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats


def run_dirs(paths: list[Path], runs_root: Path | None) -> list[tuple[str, Path]]:
    """(cell, run directory) of every policy result file under ``paths`` whose run has a metrics.csv."""
    found = []
    for path in paths:
        files = sorted(path.glob("*.json")) if path.is_dir() else [path]
        for file in files:
            if file.name == "equivalences.json":
                continue
            result = json.loads(file.read_text())
            if result.get("kind", "policy") != "policy":
                continue
            run = runs_root / result["experiment"] / result["cell"] if runs_root else Path(result["run_dir"])
            if (run / "metrics.csv").is_file():
                found.append((result["cell"], run))
    return found


def selection_row(metrics: Path) -> dict[str, Any]:
    """The criterion's pick against the final and the peak epoch of one run's metrics.csv."""
    with metrics.open() as handle:
        rows = list(csv.DictReader(handle))
    crit = np.array([float(r["model_return"]) for r in rows])
    real = np.array([float(r["eval_normalized_mean"]) for r in rows])
    pick = int(np.argmax(crit))
    return {
        "epochs": len(rows),
        "spearman": float(stats.spearmanr(crit, real)[0]),
        "picked_epoch": pick + 1,
        "picked_score": float(real[pick]),
        "final_score": float(real[-1]),
        "peak_score": float(real.max()),
        "peak_epoch": int(np.argmax(real)) + 1,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", type=Path, help="result files or results directories")
    parser.add_argument("--runs", type=Path, default=None, help="root of the run directories (default: run_dir)")
    args = parser.parse_args()
    print("| run | epochs | Spearman over epochs | epoch of max model return | real there | final | peak (epoch) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for cell, run in run_dirs(args.results, args.runs):
        r = selection_row(run / "metrics.csv")
        print(
            f"| {cell} | {r['epochs']} | {r['spearman']:.2f} | {r['picked_epoch']} | {r['picked_score']:.1f} "
            f"| {r['final_score']:.1f} | {r['peak_score']:.1f} ({r['peak_epoch']}) |"
        )


if __name__ == "__main__":
    main()
