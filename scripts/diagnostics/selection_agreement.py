"""How well the model-based selection criterion agrees with the real return, over committed result files.

For every policy result file in the results directories given (an experiment's ``results/NAME``),
the run directory it names (``run_dir``; ``--runs ROOT`` looks in ``ROOT/<experiment>/<cell>``
instead) is loaded and the final policy's `model_based_return` is computed as the training loop
computes it each epoch (1000 evenly spaced dataset starts, 20 steps in the elites' mean
prediction, no random numbers): plain, penalised with lambda as the run applied it (lambda, or
lambda over the model's median penalty on the data under ``penalty_scale = "data_median"``), and
penalised with lambda over that median for every run. Where the run's ``metrics.csv`` holds the
criterion, the recomputed final value is checked against its last row.

Per dataset it prints the Spearman rank correlation (`scipy.stats.spearmanr`) of each criterion
with the final normalised score, with a 95% interval from Fisher's z with the Bonett-Wright
standard error, sqrt((1 + rho^2 / 2) / (n - 3)) (a bootstrap of a handful of runs with tied
scores is often undefined), and for every run below ``--collapsed`` how many of the dataset's
other runs the criterion puts below it (0: it ranks the collapsed run under every good run).

Within runs, where ``metrics.csv`` has the criterion for every epoch: the Spearman correlation
over epochs with the epoch's real score, and the real score of the epoch the criterion would
pick (its maximum) against the final epoch's. ``--within-only`` gives just that, read from each
run's ``metrics.csv`` (no run is loaded, nothing recomputed; runs without a ``metrics.csv`` are
named on stderr and left out).

Usage:
    python scripts/diagnostics/selection_agreement.py results/table2 results/remedy-data-median \\
        --json selection.json
    python scripts/diagnostics/selection_agreement.py results/table2 --within-only --runs RUNS
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from focus_rs.algos.diagnostics import SavedRun, load_run, model_based_return, selection_start_rows
from focus_rs.algos.mopo import median_data_penalty
from focus_rs.data import TransitionDataset, load_dataset
from focus_rs.envs import termination_fn
from focus_rs.utils.threads import pinned_torch_threads

CRITERIA = ("model_return", "model_return_penalized_as_run", "model_return_penalized_data_median")


def result_files(folders: list[Path]) -> list[dict[str, Any]]:
    """Every policy result file of the folders (other kinds and equivalences.json are skipped)."""
    out = []
    for folder in folders:
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder} is not a results directory")
        for path in sorted(folder.glob("*.json")):
            data = json.loads(path.read_text())
            if isinstance(data, dict) and data.get("kind") == "policy":
                for key in ("cell", "dataset", "final", "run_dir"):
                    if key not in data:
                        raise ValueError(f"{path} is a policy result file without {key!r}")
                data["_path"] = str(path)
                out.append(data)
    if not out:
        raise ValueError("the results directories hold no policy result files")
    return out


def run_directory(result: dict[str, Any], runs_root: Path | None) -> Path:
    if runs_root is None:
        return Path(result["run_dir"])
    return runs_root / str(result.get("experiment", Path(result["run_dir"]).parent.name)) / str(result["cell"])


def metrics_rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def final_criterion(run: SavedRun, data: TransitionDataset) -> dict[str, float]:
    """The final policy's criterion, plain and penalised both ways (see the module docstring)."""
    obs = np.asarray(data.observations, np.float32)
    starts = obs[selection_start_rows(len(obs))]
    mopo = run.config["mopo"]
    source, kind = str(mopo.get("penalty_source", "all")), str(mopo.get("penalty_kind", "max_aleatoric"))
    actions = np.asarray(data.actions).reshape(len(obs), -1)
    median = median_data_penalty(run.model, data.observations, actions, run.model.obs_dim, source, kind)
    applied = run.penalty_coef / median if mopo.get("penalty_scale", "raw") == "data_median" else run.penalty_coef

    def returns(coef: float) -> dict[str, float]:
        act_fn = lambda o: run.agent.act(o, deterministic=True)  # noqa: E731
        return model_based_return(
            act_fn, run.model, starts, termination_fn(run.env_id), coef, source, penalty_kind=kind
        )

    as_run = returns(applied)
    return {
        "model_return": as_run["model_return"],
        "model_return_penalized_as_run": as_run["model_return_penalized"],
        "model_return_penalized_data_median": returns(run.penalty_coef / median)["model_return_penalized"],
        "penalty_coef_applied": applied,
        "penalty_data_median": median,
    }


def spearman_interval(x: list[float], y: list[float]) -> dict[str, Any]:
    """Spearman's rho, its p-value and a 95% Fisher-z interval (Bonett-Wright standard error)."""
    n = len(x)
    if n < 4 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return {"n": n, "rho": None, "p": None, "ci95": None}
    rho, p = stats.spearmanr(x, y)
    rho = float(rho)
    if abs(rho) >= 1.0 - 1e-12:
        return {"n": n, "rho": rho, "p": float(p), "ci95": None}  # Fisher's z is infinite at |rho| = 1
    z, se = math.atanh(rho), math.sqrt((1 + rho**2 / 2) / (n - 3))
    half = float(stats.norm.ppf(0.975)) * se
    return {"n": n, "rho": rho, "p": float(p), "ci95": [math.tanh(z - half), math.tanh(z + half)]}


def within_run(rows: list[dict[str, str]]) -> dict[str, Any] | None:
    """Over a run's epochs: the criterion's agreement with the real score, and the epoch it picks."""
    if not rows or "model_return" not in rows[0]:
        return None
    crit = [float(r["model_return"]) for r in rows]
    real = [float(r["eval_normalized_mean"]) for r in rows]
    picked = int(np.argmax(crit))
    agree = spearman_interval(crit, real)
    return {
        "epochs": len(rows),
        "spearman": agree["rho"],
        "picked_epoch": picked + 1,
        "picked_epoch_normalized": real[picked],
        "final_normalized": real[-1],
        "best_normalized": max(real),
        "best_epoch": int(np.argmax(real)) + 1,
    }


def analyse(results: list[dict[str, Any]], runs_root: Path | None, collapsed: float) -> dict[str, Any]:
    datasets: dict[str, TransitionDataset] = {}
    runs = []
    for result in results:
        run_dir = run_directory(result, runs_root)
        if not (run_dir / "resolved.json").is_file() or not (run_dir / "world_model").is_dir():
            raise FileNotFoundError(f"{result['_path']} names {run_dir}, which is not a finished run directory")
        run = load_run(run_dir)
        if run.dataset not in datasets:
            datasets[run.dataset] = load_dataset(run.dataset)
        crit = final_criterion(run, datasets[run.dataset])
        rows = metrics_rows(run_dir)
        entry: dict[str, Any] = {
            "experiment": result.get("experiment", run_dir.parent.name),
            "cell": result["cell"],
            "dataset": result["dataset"],
            "final_normalized": float(result["final"]["normalized_mean"]),
            **crit,
            "within_run": within_run(rows),
        }
        if rows and "model_return" in rows[-1]:
            # The same computation as the training loop's last epoch: a mismatch is a wrong recomputation.
            entry["reproduces_metrics"] = bool(np.isclose(float(rows[-1]["model_return"]), crit["model_return"]))
        runs.append(entry)
        print(f"measured {entry['experiment']}/{entry['cell']}", file=sys.stderr)

    per_dataset: dict[str, Any] = {}
    for name in sorted({r["dataset"] for r in runs}):
        group = [r for r in runs if r["dataset"] == name]
        finals = [r["final_normalized"] for r in group]
        out: dict[str, Any] = {"runs": len(group)}
        for criterion in CRITERIA:
            values = [r[criterion] for r in group]
            out[criterion] = spearman_interval(values, finals)
            # With no good run in the dataset there is nothing to rank a collapse under.
            good = any(r["final_normalized"] >= collapsed for r in group)
            out[criterion]["collapsed"] = {
                f"{r['experiment']}/{r['cell']}": sum(
                    1
                    for o in group
                    if o is not r and o["final_normalized"] >= collapsed and o[criterion] < r[criterion]
                )
                for r in group
                if good and r["final_normalized"] < collapsed
            }
        per_dataset[name] = out
    return {"collapsed_below": collapsed, "per_dataset": per_dataset, "runs": runs}


def analyse_within(results: list[dict[str, Any]], runs_root: Path | None) -> dict[str, Any]:
    """The within-run part of `analyse` alone, from each run's metrics.csv."""
    runs = []
    for result in results:
        run_dir = run_directory(result, runs_root)
        if not (run_dir / "metrics.csv").is_file():
            print(f"skipped {result['cell']}: {run_dir} has no metrics.csv", file=sys.stderr)
            continue
        runs.append(
            {
                "experiment": result.get("experiment", run_dir.parent.name),
                "cell": result["cell"],
                "dataset": result["dataset"],
                "final_normalized": float(result["final"]["normalized_mean"]),
                "within_run": within_run(metrics_rows(run_dir)),
            }
        )
    return {"runs": runs}


def _fmt_agree(a: dict[str, Any]) -> str:
    if a["rho"] is None:
        return "-"
    if a["ci95"] is None:
        return f"{a['rho']:.2f} (p {a['p']:.2g}; no interval at rho = +-1)"
    return f"{a['rho']:.2f} [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}] (p {a['p']:.2g})"


def markdown(report: dict[str, Any]) -> str:
    lines = []
    if "per_dataset" in report:
        lines += [
            "| dataset | runs | model return | penalised, as run | penalised, lambda / data median | "
            f"collapsed runs (< {report['collapsed_below']:g}): good runs ranked below, by criterion |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
    for name, d in report.get("per_dataset", {}).items():
        collapsed = d["model_return"]["collapsed"]
        flags = "; ".join(
            f"{cell}: " + " / ".join(str(d[c]["collapsed"][cell]) for c in CRITERIA) for cell in collapsed
        )
        lines.append(
            f"| {name} | {d['runs']} | {_fmt_agree(d['model_return'])} | "
            f"{_fmt_agree(d['model_return_penalized_as_run'])} | "
            f"{_fmt_agree(d['model_return_penalized_data_median'])} | {flags or '-'} |"
        )
    within = [r for r in report["runs"] if r["within_run"] is not None]
    if within:
        lines += [
            *([""] if lines else []),
            "| run | final | epoch the criterion picks (its score) | best epoch's score (epoch) | Spearman over epochs |",
            "| --- | --- | --- | --- | --- |",
        ]
        for r in within:
            w = r["within_run"]
            rho = "-" if w["spearman"] is None else f"{w['spearman']:.2f}"
            lines.append(
                f"| {r['experiment']}/{r['cell']} | {w['final_normalized']:.1f} | {w['picked_epoch']} "
                f"({w['picked_epoch_normalized']:.1f}) | {w['best_normalized']:.1f} ({w['best_epoch']}) | {rho} |"
            )
    unmatched = [f"{r['experiment']}/{r['cell']}" for r in report["runs"] if r.get("reproduces_metrics") is False]
    if unmatched:
        lines += ["", "The recomputed final criterion differs from metrics.csv for: " + ", ".join(unmatched)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("results", nargs="+", help="results directories (results/NAME) of policy experiments")
    parser.add_argument("--runs", default=None, help="root of the run directories (default: each file's run_dir)")
    parser.add_argument("--collapsed", type=float, default=90.0, help="a final score below this is a collapse")
    parser.add_argument("--json", default=None, help="also write the full report here")
    parser.add_argument(
        "--within-only", action="store_true", help="only the within-run part, from each run's metrics.csv"
    )
    args = parser.parse_args(argv)
    runs_root = None if args.runs is None else Path(args.runs)
    try:
        results = result_files([Path(p) for p in args.results])
        if args.within_only:
            report = analyse_within(results, runs_root)
        else:
            with pinned_torch_threads(1):
                report = analyse(results, runs_root, args.collapsed)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(markdown(report))
    if args.json is not None:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
