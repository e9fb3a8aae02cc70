"""`focus-rs experiment report`: tables and figures from result files alone.

Policy experiments: per (dataset, method) the final evaluation over seeds (mean +- std, raw and
normalised), the interquartile mean (IQM) of the normalised final return with a 95% stratified
bootstrap interval, the probability of improvement of each method over MOPO with its interval
(rliable's `aggregate_iqm` and `probability_of_improvement`, resampled per stratum by scipy's
`bootstrap`), the masks' accuracy; figures: learning curves per dataset (every method, 95%
bootstrap band of the mean per evaluation), the generalisation curve over mixed-X datasets
(return and world-model error against X). Structure experiments: Table 1 (accuracy against n,
variance, efficiency) and its figure, and every threshold rule reapplied to the stored p-values.
Each experiment also gets a summary table, which `update_readme` writes into a markdown file's
``<!-- report:NAME -->`` block.

Cells of one row whose results were made by other settings or other code are flagged, and so are
results whose code differs from the running checkout's.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from focus_rs.experiments.results import code_identity, code_version, read_results, recorded_hash, result_scope

__all__ = [
    "THRESHOLD_RULES",
    "ReportFiles",
    "iqm_interval",
    "policy_rows",
    "probability_of_improvement",
    "readme_blocks",
    "threshold_rule_rows",
    "update_readme",
    "write_report",
]

_MIXED = re.compile(r"^mixed-(\d+(?:\.\d+)?)$")
# Table order: the paper's methods first, then the reference rows.
_ORDER = (
    "focus",
    "mopo",
    "lncm",
    "focus-kci",
    "focus-condition",
    "true-mask",
    "true-mask-exact",
    "true-mask-effective",
    "mopo-shared",
)


# What the dagger on a summary table's cell means.
_DAGGER_NOTE = "† = flagged by the report (mixed code versions or settings, or code that differs from this checkout's)."
# How a README summary names each method.
_LABELS = {
    "focus": "FOCUS",
    "mopo": "MOPO",
    "lncm": "LNCM",
    "focus-kci": "FOCUS(-KCI)",
    "focus-condition": "FOCUS(-CONDITION)",
    "true-mask": "true mask",
    "true-mask-exact": "true mask (exact)",
    "true-mask-effective": "true mask (effective)",
    "mopo-shared": "MOPO (shared network)",
}


@dataclass
class ReportFiles:
    """What `write_report` wrote.

    Attributes:
        markdown: the markdown tables, one per experiment.
        csv: the CSV tables.
        figures: the figure files.
        flags: human-readable warnings (mixed code versions or settings).
        summaries: experiment name -> its summary table (markdown lines): what a README block
            of that experiment shows (`update_readme`).
        readme_blocks: the experiments whose README block was rewritten (``readme=``).
    """

    markdown: list[Path] = field(default_factory=list)
    csv: list[Path] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)
    summaries: dict[str, list[str]] = field(default_factory=dict)
    readme_blocks: list[str] = field(default_factory=list)


def _stratified_interval(strata: list[np.ndarray], statistic: Any, reps: int, seed: int) -> tuple[float, float, float]:
    """A statistic of several samples with its 95% percentile bootstrap interval, each sample
    (stratum: one task's runs) resampled on its own: rliable's stratified bootstrap.

    The resampling is scipy's `bootstrap` (one sample per stratum), not rliable's
    `get_interval_estimates`: that one hands a legacy RandomState to `arch`, which arch >= 8 (the
    releases that work with pandas 3) refuses. The statistics are rliable's own.
    """
    from scipy.stats import bootstrap

    point = float(statistic(*strata))
    if any(len(s) < 2 for s in strata) or all(np.ptp(s) == 0 for s in strata):
        return point, float("nan"), float("nan")  # one run per stratum (or no spread): no interval
    result = bootstrap(
        tuple(np.asarray(s, dtype=float) for s in strata),
        statistic,
        n_resamples=reps,
        vectorized=False,
        method="percentile",
        confidence_level=0.95,
        rng=np.random.default_rng(seed),
    )
    return point, float(result.confidence_interval.low), float(result.confidence_interval.high)


def iqm_interval(scores: np.ndarray, reps: int, seed: int) -> tuple[float, float, float]:
    """IQM (rliable's `aggregate_iqm`) of a (runs, tasks) matrix with its 95% stratified bootstrap interval."""
    from rliable import metrics

    scores = np.asarray(scores, dtype=float)
    return _stratified_interval(
        [scores[:, t] for t in range(scores.shape[1])],
        lambda *columns: metrics.aggregate_iqm(np.stack(columns, axis=1)),
        reps,
        seed,
    )


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int, seed: int) -> tuple[float, float, float]:
    """P(X > Y) (rliable's `probability_of_improvement`) of two (runs, tasks) matrices over the same
    tasks, with its 95% bootstrap interval (runs of X and of Y resampled per task, independently)."""
    from rliable import metrics

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    tasks = x.shape[1]
    if y.shape[1] != tasks:
        raise ValueError(f"x has {tasks} tasks and y {y.shape[1]}; they must be scored on the same tasks")

    def statistic(*columns: np.ndarray) -> float:
        return float(
            metrics.probability_of_improvement(np.stack(columns[:tasks], axis=1), np.stack(columns[tasks:], axis=1))
        )

    return _stratified_interval(
        [x[:, t] for t in range(tasks)] + [y[:, t] for t in range(tasks)], statistic, reps, seed
    )


def _mean_band(curves: np.ndarray, reps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs of each column of a (runs, evaluations) matrix with a 95% bootstrap band."""
    from scipy.stats import bootstrap

    curves = np.asarray(curves, dtype=float)
    mean = curves.mean(axis=0)
    if curves.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    low, high = np.empty_like(mean), np.empty_like(mean)
    for j in range(curves.shape[1]):
        column = curves[:, j]
        if np.ptp(column) == 0:
            low[j] = high[j] = column[0]
            continue
        result = bootstrap(
            (column,), np.mean, n_resamples=reps, vectorized=True, method="percentile", rng=np.random.default_rng(seed)
        )
        low[j], high[j] = result.confidence_interval.low, result.confidence_interval.high
    return mean, low, high


def _order_key(method: str) -> tuple[int, str]:
    """Table order of a method: the paper's methods first, then the reference rows, then the rest by name."""
    return (_ORDER.index(method) if method in _ORDER else len(_ORDER), method)


def _order(methods: Any) -> list[str]:
    return sorted(methods, key=_order_key)


def _fmt(mean: float, std: float | None = None, digits: int = 1) -> str:
    if mean is None or not math.isfinite(mean):
        return ""
    if std is None or not math.isfinite(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} +- {std:.{digits}f}"


def _interval(point: float, low: float, high: float, digits: int = 1) -> str:
    if not math.isfinite(point):
        return ""
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{point:.{digits}f}"
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _flags(group: list[dict[str, Any]], folder: Path | None) -> list[str]:
    """Warnings of one table row: its results' settings or code differ, or differ from this
    checkout's (code hashes of today's scheme, linked ones in the folder's equivalences as one),
    or its results were made on differing data (content hashes) or numeric libraries."""
    flags = []
    if len({r["settings_fingerprint"] for r in group}) > 1:
        flags.append("mixed settings")
    identities = {code_identity(recorded_hash(r)[0], folder) for r in group}
    if None in identities:
        flags.append("code version unknown")
    if len(identities) > 1:
        flags.append("mixed code versions")
    current = {code_identity(code_version(result_scope(r))["source_hash"], folder) for r in group}
    if identities - {None} - current:
        flags.append("code differs from this checkout")
    # Recorded values only: results made before a field was recorded neither mix nor agree.
    if len({r["dataset_sha256"] for r in group if r.get("dataset_sha256")}) > 1:
        flags.append("mixed datasets")
    libraries = {
        json.dumps(r["code_version"]["libraries"], sort_keys=True)
        for r in group
        if isinstance(r.get("code_version", {}).get("libraries"), dict)
    }
    if len(libraries) > 1:
        flags.append("mixed libraries")
    return flags


def _experiments(results_dir: Path) -> dict[str, Path]:
    if any(results_dir.glob("*.json")):
        return {results_dir.name: results_dir}
    found = {p.name: p for p in sorted(results_dir.iterdir()) if p.is_dir() and any(p.glob("*.json"))}
    if not found:
        raise FileNotFoundError(f"no result files (*.json) in {results_dir} or its sub-folders")
    return found


def write_report(
    results_dir: str | Path,
    out: str | Path | None = None,
    reps: int = 2000,
    seed: int = 0,
    readme: str | Path | None = None,
) -> ReportFiles:
    """Tables and figures for the experiment(s) in ``results_dir``.

    Args:
        results_dir: one experiment's folder (``results/table2``) or a folder of them (``results``).
        out: where the files go (default ``<experiment folder>/report``; with several experiments,
            ``<out>/<experiment>``).
        reps: bootstrap replications of every interval.
        seed: seed of the bootstrap.
        readme: a markdown file whose blocks ``<!-- report:NAME -->`` ... ``<!-- /report:NAME -->``
            get experiment NAME's summary table (`update_readme`); its markers are checked
            before any result is read.
    """
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise FileNotFoundError(f"results folder {results_dir} not found")
    if readme is not None:
        _read_readme(Path(readme))
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 10:
        raise ValueError(f"reps must be an int >= 10, got {reps!r}")
    experiments = _experiments(results_dir)
    files = ReportFiles()
    for name, folder in experiments.items():
        if out is None:
            target = folder / "report"
        else:
            target = Path(out) / name if len(experiments) > 1 else Path(out)
        target.mkdir(parents=True, exist_ok=True)
        results = read_results(folder)
        kinds = {r.get("kind", "policy") for r in results}
        if "policy" in kinds:
            policy = [r for r in results if r.get("kind", "policy") == "policy"]
            _policy_report(name, policy, folder, target, reps, seed, files)
        if "structure" in kinds:
            _structure_report(name, [r for r in results if r.get("kind") == "structure"], folder, target, files)
    if readme is not None:
        files.readme_blocks = update_readme(readme, files.summaries)
    return files


_BEGIN = re.compile(r"^<!-- report:([A-Za-z0-9_.-]+) -->$")
_END = re.compile(r"^<!-- /report:([A-Za-z0-9_.-]+) -->$")


def readme_blocks(text: str) -> dict[str, tuple[int, int]]:
    """The report blocks of a markdown text: name -> (line of its begin marker, line of its end
    marker), 0-based. ValueError (naming the line) for a marker without its partner, a nested or
    repeated block."""
    blocks: dict[str, tuple[int, int]] = {}
    open_name, open_line = None, -1
    for i, line in enumerate(text.splitlines()):
        begin, end = _BEGIN.match(line.strip()), _END.match(line.strip())
        if begin:
            if open_name is not None:
                raise ValueError(f"line {i + 1}: block {begin[1]!r} begins inside block {open_name!r}")
            if begin[1] in blocks:
                raise ValueError(f"line {i + 1}: a second block {begin[1]!r}")
            open_name, open_line = begin[1], i
        elif end:
            if end[1] != open_name:
                raise ValueError(f"line {i + 1}: end of block {end[1]!r} without its begin marker")
            blocks[end[1]] = (open_line, i)
            open_name = None
    if open_name is not None:
        raise ValueError(f"line {open_line + 1}: block {open_name!r} has no end marker <!-- /report:{open_name} -->")
    return blocks


def _read_readme(path: Path) -> tuple[str, dict[str, tuple[int, int]]]:
    """A markdown file's text and its report blocks; a malformed block is a ValueError naming the file."""
    text = path.read_text()
    try:
        return text, readme_blocks(text)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def update_readme(path: str | Path, summaries: dict[str, list[str]]) -> list[str]:
    """Replace the lines inside each ``<!-- report:NAME -->`` block of ``path`` by ``summaries[NAME]``
    (the text outside the blocks is kept byte for byte; the file is replaced atomically, so a
    failure leaves it as it was). Returns the names rewritten; blocks without a summary stay."""
    path = Path(path)
    text, blocks = _read_readme(path)
    lines = text.splitlines(keepends=True)
    done = []
    for name, (begin, end) in sorted(blocks.items(), key=lambda kv: -kv[1][0]):
        if name not in summaries:
            continue
        lines[begin + 1 : end] = [line + "\n" for line in summaries[name]]
        done.append(name)
    if done:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as handle:
                handle.write("".join(lines))
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return sorted(done)


# ---------------------------------------------------------------------------------------------
# policy experiments
def policy_rows(
    results: list[dict[str, Any]], reps: int = 2000, seed: int = 0, folder: Path | None = None
) -> list[dict[str, Any]]:
    """One row per (dataset, method): the statistics of the markdown and CSV tables (``folder``:
    the experiment folder whose equivalences link code hashes)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        groups[(r["dataset"], r["method"])].append(r)
    rows = []
    for dataset in sorted({d for d, _ in groups}):
        methods = _order(m for d, m in groups if d == dataset)
        baseline = groups.get((dataset, "mopo"))
        for method in methods:
            group = sorted(groups[(dataset, method)], key=lambda r: r["seed"])
            raw = np.array([r["final"]["return_mean"] for r in group])
            norm = np.array([r["final"]["normalized_mean"] for r in group])
            iqm, low, high = iqm_interval(norm[:, None], reps, seed)
            row: dict[str, Any] = {
                "dataset": dataset,
                "method": method,
                "seeds": " ".join(str(r["seed"]) for r in group),
                "n": len(group),
                "return_mean": float(raw.mean()),
                "return_std": float(raw.std(ddof=1)) if len(raw) > 1 else float("nan"),
                "normalized_mean": float(norm.mean()),
                "normalized_std": float(norm.std(ddof=1)) if len(norm) > 1 else float("nan"),
                # The README's selection score: the mean of the last 5 evaluations (one evaluation
                # swings by up to 100 normalised points between epochs on the car).
                "last5_normalized_mean": float(
                    np.mean([np.mean([p["normalized_mean"] for p in r["curve"][-5:]]) for r in group])
                ),
                "iqm": iqm,
                "iqm_low": low,
                "iqm_high": high,
                "H": sorted({r.get("rollout_horizon") for r in group}, key=str),
                "lambda": sorted({r.get("penalty_coef") for r in group}, key=str),
            }
            for kind in ("exact", "effective"):
                values = [r["mask_accuracy"].get(kind) for r in group if r.get("mask_accuracy")]
                values = [v for v in values if v is not None]
                row[f"mask_accuracy_{kind}"] = float(np.mean(values)) if values else float("nan")
            if baseline is not None and method != "mopo":
                base = np.array([r["final"]["normalized_mean"] for r in baseline])
                p, p_low, p_high = probability_of_improvement(norm[:, None], base[:, None], reps, seed)
                row.update(poi_vs_mopo=p, poi_low=p_low, poi_high=p_high)
            row["flags"] = "; ".join(_flags(group, folder))
            rows.append(row)
    return rows


def _overall(results: list[dict[str, Any]], reps: int, seed: int) -> list[dict[str, Any]]:
    """Per method across all datasets: IQM over the (runs, datasets) matrix (stratified by dataset)
    and P(method > MOPO); only where the method has the same number of seeds on every dataset."""
    by_method: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in sorted(results, key=lambda r: r["seed"]):
        by_method[r["method"]][r["dataset"]].append(r["final"]["normalized_mean"])
    datasets = sorted({r["dataset"] for r in results})

    def matrix(method: str) -> np.ndarray | None:
        cols = by_method[method]
        if sorted(cols) != datasets or len({len(v) for v in cols.values()}) != 1:
            return None
        return np.array([cols[d] for d in datasets]).T

    rows = []
    base = matrix("mopo") if "mopo" in by_method else None
    for method in _order(by_method):
        scores = matrix(method)
        if scores is None:
            rows.append({"method": method, "note": "unequal seeds across datasets or a dataset missing: no aggregate"})
            continue
        iqm, low, high = iqm_interval(scores, reps, seed)
        row = {
            "method": method,
            "runs": scores.shape[0],
            "tasks": scores.shape[1],
            "iqm": iqm,
            "iqm_low": low,
            "iqm_high": high,
        }
        if base is not None and method != "mopo":
            row["poi"] = probability_of_improvement(scores, base, reps, seed)
        rows.append(row)
    return rows


def _policy_report(
    name: str, results: list[dict[str, Any]], folder: Path, target: Path, reps: int, seed: int, files: ReportFiles
) -> None:
    rows = policy_rows(results, reps, seed, folder)
    overall = _overall(results, reps, seed) if len({r["dataset"] for r in results}) > 1 else []
    lines = [
        f"# {name}",
        "",
        (
            f"{len(results)} result files; final evaluation (10 deterministic episodes unless the spec says "
            "otherwise) per seed, then mean +- std over seeds; IQM of the normalised score with its 95% stratified "
            "bootstrap interval and P(method > MOPO) with its 95% interval (rliable's metrics; percentile bootstrap, "
            f"{reps} replications, seed {seed}; no interval with one seed)."
        ),
        "",
        (
            "| dataset | method | seeds | H | lambda | return | normalised | last-5 normalised "
            "| IQM normalised [95% CI] | P(> MOPO) [95% CI] | mask accuracy (exact / effective) | flags |"
        ),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        poi = "" if "poi_vs_mopo" not in row else _interval(row["poi_vs_mopo"], row["poi_low"], row["poi_high"], 2)
        acc = " / ".join(
            "" if math.isnan(row[f"mask_accuracy_{k}"]) else f"{100 * row[f'mask_accuracy_{k}']:.1f}%"
            for k in ("exact", "effective")
        )
        lines.append(
            f"| {row['dataset']} | {row['method']} | {row['n']} ({row['seeds']}) | {','.join(map(str, row['H']))} "
            f"| {','.join(map(str, row['lambda']))} | {_fmt(row['return_mean'], row['return_std'])} "
            f"| {_fmt(row['normalized_mean'], row['normalized_std'])} | {_fmt(row['last5_normalized_mean'])} "
            f"| {_interval(row['iqm'], row['iqm_low'], row['iqm_high'])} | {poi} | {acc} | {row['flags']} |"
        )
    if overall:
        lines += [
            "",
            "All datasets (runs x datasets, bootstrap stratified by dataset):",
            "",
            "| method | IQM normalised [95% CI] | P(> MOPO) [95% CI] |",
            "| --- | --- | --- |",
        ]
        for row in overall:
            if "note" in row:
                lines.append(f"| {row['method']} | {row['note']} | |")
                continue
            # row["poi"] is probability_of_improvement's (point, low, high).
            poi = "" if "poi" not in row else _interval(*cast(tuple[float, float, float], row["poi"]), 2)
            lines.append(f"| {row['method']} | {_interval(row['iqm'], row['iqm_low'], row['iqm_high'])} | {poi} |")
    flagged = [f"{r['dataset']} / {r['method']}: {r['flags']}" for r in rows if r["flags"]]
    files.flags += [f"{name}: {f}" for f in flagged]
    if flagged:
        lines += ["", "Flagged rows (rerun with `focus-rs experiment run SPEC --only-stale`):", ""] + [
            f"- {f}" for f in flagged
        ]

    figures = _learning_curves(name, results, target, reps, seed)
    gen = _generalisation_figure(name, results, target, reps, seed)
    if gen is not None:
        figures.append(gen)
    lines += ["", "Figures: " + ", ".join(f"`{p.name}`" for p in figures)]
    md = target / f"{name}.md"
    md.write_text("\n".join(lines) + "\n")
    columns = [
        "dataset",
        "method",
        "n",
        "seeds",
        "H",
        "lambda",
        "return_mean",
        "return_std",
        "normalized_mean",
        "normalized_std",
        "last5_normalized_mean",
        "iqm",
        "iqm_low",
        "iqm_high",
        "poi_vs_mopo",
        "poi_low",
        "poi_high",
        "mask_accuracy_exact",
        "mask_accuracy_effective",
        "flags",
    ]
    csv_path = target / f"{name}.csv"
    _write_csv(
        csv_path,
        columns,
        [{**r, "H": " ".join(map(str, r["H"])), "lambda": " ".join(map(str, r["lambda"]))} for r in rows],
    )
    files.markdown.append(md)
    files.csv.append(csv_path)
    files.figures += figures
    files.summaries[name] = _policy_summary(rows, len(results))


def _policy_summary(rows: list[dict[str, Any]], n_results: int) -> list[str]:
    """The README table of a policy experiment: datasets x methods, raw return mean +- std over
    seeds, then the seed count and the normalised IQM with its interval; a dagger on flagged cells."""
    methods = _order({r["method"] for r in rows})
    by_cell = {(r["dataset"], r["method"]): r for r in rows}
    lines = [
        "| dataset | " + " | ".join(_LABELS.get(m, m) for m in methods) + " |",
        "| --- | " + " | ".join("---" for _ in methods) + " |",
    ]
    for dataset in sorted({r["dataset"] for r in rows}):
        cells = []
        for method in methods:
            row = by_cell.get((dataset, method))
            if row is None:
                cells.append("")
                continue
            iqm = _interval(row["iqm"], row["iqm_low"], row["iqm_high"])
            dagger = " †" if row["flags"] else ""
            cells.append(f"{_fmt(row['return_mean'], row['return_std'])} ({row['n']}; {iqm}){dagger}")
        lines.append(f"| {dataset} | " + " | ".join(cells) + " |")
    lines += [
        "",
        (
            f"{n_results} result files. Raw return mean +- std over seeds (seeds; IQM of the normalised score "
            f"with its 95% stratified bootstrap interval); {_DAGGER_NOTE}"
        ),
    ]
    return lines


def _write_csv(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    path.write_text(buffer.getvalue())


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _learning_curves(name: str, results: list[dict[str, Any]], target: Path, reps: int, seed: int) -> list[Path]:
    plt = _pyplot()
    paths = []
    for dataset in sorted({r["dataset"] for r in results}):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for method in _order({r["method"] for r in results if r["dataset"] == dataset}):
            group = [r for r in results if r["dataset"] == dataset and r["method"] == method and r.get("curve")]
            if not group:
                continue
            length = min(len(r["curve"]) for r in group)
            curves = np.array([[p["normalized_mean"] for p in r["curve"][:length]] for r in group])
            steps = np.array([p["steps"] for p in group[0]["curve"][:length]])
            mean, low, high = _mean_band(curves, reps, seed)
            (line,) = ax.plot(steps, mean, label=f"{method} ({len(group)})")
            ax.fill_between(steps, low, high, alpha=0.2, color=line.get_color())
        ax.set_xlabel("SAC gradient steps")
        ax.set_ylabel("normalised return (mean over seeds, 95% CI)")
        ax.set_title(f"{name}: {dataset}")
        ax.legend(loc="best", fontsize=7)
        fig.tight_layout()
        path = target / f"curves_{dataset}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _mix_ratio(result: dict[str, Any]) -> float | None:
    match = _MIXED.match(str(result.get("dataset_kind") or ""))
    return None if match is None else float(match.group(1))


def _generalisation_figure(name: str, results: list[dict[str, Any]], target: Path, reps: int, seed: int) -> Path | None:
    """Return and world-model error against the mixing ratio X of mixed-X datasets (>= 2 ratios)."""
    mixed = [r for r in results if _mix_ratio(r) is not None]
    ratios = sorted({ratio for r in mixed if (ratio := _mix_ratio(r)) is not None})
    if len(ratios) < 2:
        return None
    error_sets = sorted({k for r in mixed for k in (r.get("model_error") or {})})
    plt = _pyplot()
    panels = 1 + len(error_sets)
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 4), squeeze=False)
    for method in _order({r["method"] for r in mixed}):
        xs, means, lows, highs = [], [], [], []
        errors: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
        for x in ratios:
            group = [r for r in mixed if r["method"] == method and _mix_ratio(r) == x]
            if not group:
                continue
            scores = np.array([r["final"]["normalized_mean"] for r in group])[:, None]
            mean, low, high = _mean_band(scores, reps, seed)
            xs.append(x)
            means.append(float(mean[0]))
            lows.append(float(low[0]))
            highs.append(float(high[0]))
            for source in error_sets:
                values = [
                    r["model_error"][source]["next_state_mse"] for r in group if source in (r.get("model_error") or {})
                ]
                if values:
                    errors[source].append((x, float(np.mean(values)), float(np.std(values))))
        (line,) = axes[0][0].plot(xs, means, marker="o", label=method)
        axes[0][0].fill_between(xs, lows, highs, alpha=0.2, color=line.get_color())
        for i, source in enumerate(error_sets, start=1):
            if errors[source]:
                ex, em, es = (np.array(v) for v in zip(*errors[source], strict=True))
                axes[0][i].errorbar(ex, em, yerr=es, marker="o", capsize=3, label=method, color=line.get_color())
    axes[0][0].set_xlabel("X (% of medium-replay added to medium)")
    axes[0][0].set_ylabel("final normalised return (mean, 95% CI)")
    axes[0][0].legend(fontsize=8)
    for i, source in enumerate(error_sets, start=1):
        axes[0][i].set_xlabel("X (% of medium-replay added to medium)")
        axes[0][i].set_ylabel("next-state MSE (mean +- std over seeds)")
        axes[0][i].set_title(f"world-model error on {source}", fontsize=9)
        axes[0][i].legend(fontsize=8)
    fig.suptitle(f"{name}: generalisation over mixed-X datasets")
    fig.tight_layout()
    path = target / "generalisation.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# structure experiments (Table 1)
def _structure_report(name: str, results: list[dict[str, Any]], folder: Path, target: Path, files: ReportFiles) -> None:
    lines = [
        f"# {name}",
        "",
        (
            f"{len(results)} result files. Structure accuracy (share of mask cells equal to the true mask), "
            "mean +- std over seeds; efficiency = the same mask on every seed and accuracy >= 0.95."
        ),
        "",
    ]
    csv_rows = []
    figures = []
    plt = _pyplot()
    for dataset in sorted({r["dataset"] for r in results}):
        subset = [r for r in results if r["dataset"] == dataset]
        sizes = sorted({r["size"] for r in subset})
        kinds = ["exact"]
        if any(r["mask_accuracy"].get("effective") != r["mask_accuracy"].get("exact") for r in subset):
            kinds.append("effective")
        for kind in kinds:
            lines += [
                f"## {dataset}, against the {kind} mask",
                "",
                "| method | "
                + " | ".join(f"n = {n}" for n in sizes)
                + f" | variance at {sizes[-1]} | efficient at | flags |",
                "| --- | " + " | ".join("---" for _ in sizes) + " | --- | --- | --- |",
            ]
            fig, ax = plt.subplots(figsize=(6, 4))
            for method in _order({r["method"] for r in subset}):
                cells, means, stds = [], [], []
                efficient = []
                flags: set[str] = set()
                for n in sizes:
                    group = sorted(
                        (r for r in subset if r["method"] == method and r["size"] == n), key=lambda r: r["seed"]
                    )
                    acc = np.array(
                        [r["mask_accuracy"].get(kind) for r in group if r["mask_accuracy"].get(kind) is not None]
                    )
                    if acc.size == 0:
                        cells.append("")
                        means.append(np.nan)
                        stds.append(np.nan)
                        continue
                    group_flags = _flags(group, folder)
                    flags.update(group_flags)
                    means.append(float(acc.mean()))
                    stds.append(float(acc.std()))
                    cells.append(f"{acc.mean():.3f} +- {acc.std():.3f} ({acc.size})")
                    same = all(r["mask"] == group[0]["mask"] for r in group)
                    is_efficient = bool(same and acc.min() >= 0.95)
                    if is_efficient:
                        efficient.append(n)
                    csv_rows.append(
                        {
                            "dataset": dataset,
                            "truth": kind,
                            "method": method,
                            "n": n,
                            "seeds": acc.size,
                            "accuracy_mean": means[-1],
                            "accuracy_std": stds[-1],
                            "variance": float(acc.var()),
                            "same_mask_all_seeds": same,
                            "mean_edges": float(np.mean([r["mask_edges"] for r in group])),
                            "mean_seconds": float(np.mean([r["seconds"] for r in group])),
                            "flags": "; ".join(group_flags),
                            # Read by the summary table, not written to the CSV.
                            "efficient": is_efficient,
                        }
                    )
                variance = "" if np.isnan(stds[-1]) else f"{stds[-1] ** 2:.4f}"
                lines.append(
                    f"| {method} | " + " | ".join(cells) + f" | {variance} | {efficient[0] if efficient else 'no n'} "
                    f"| {'; '.join(sorted(flags))} |"
                )
                if flags:
                    files.flags.append(f"{name}: {dataset} / {method}: {'; '.join(sorted(flags))}")
                ax.errorbar(sizes, means, yerr=stds, marker="o", capsize=3, label=method)
            ax.set_xscale("log")
            ax.set_xticks(sizes)
            ax.set_xticklabels([str(n) for n in sizes])
            ax.set_xlabel("transitions n")
            ax.set_ylabel(f"accuracy against the {kind} mask (mean +- std)")
            ax.set_title(f"{name}: {dataset}")
            ax.legend(fontsize=8)
            fig.tight_layout()
            path = target / f"accuracy_{dataset}_{kind}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            figures.append(path)
            lines.append("")
    files.summaries[name] = _structure_summary(csv_rows, len(results))
    rule_lines, rule_rows = threshold_rule_rows(results)
    lines += rule_lines
    lines.append("Figures: " + ", ".join(f"`{p.name}`" for p in figures))
    md = target / f"{name}.md"
    md.write_text("\n".join(lines) + "\n")
    csv_path = target / f"{name}.csv"
    _write_csv(
        csv_path,
        [
            "dataset",
            "truth",
            "method",
            "n",
            "seeds",
            "accuracy_mean",
            "accuracy_std",
            "variance",
            "same_mask_all_seeds",
            "mean_edges",
            "mean_seconds",
            "flags",
        ],
        csv_rows,
    )
    files.markdown.append(md)
    files.csv.append(csv_path)
    if rule_rows:
        rules_csv = target / f"{name}_threshold_rules.csv"
        _write_csv(rules_csv, list(rule_rows[0]), rule_rows)
        files.csv.append(rules_csv)
    files.figures += figures


#: The threshold rules the structure report reapplies to every stored p-value matrix: the one the
#: cell ran with, fixed levels, Benjamini-Hochberg, Bonferroni over the sweep's tests, and the
#: large-n routes' n-aware level (alpha 0.01 x min(1, 2000 / n)).
THRESHOLD_RULES = ("as run", "alpha 0.05", "alpha 0.01", "alpha 0.001", "fdr 0.05", "bonferroni 0.05", "n-aware")


def _rule_threshold(rule: str, pvalues: np.ndarray, result: dict[str, Any]) -> float:
    from focus_rs.large_n import large_n_auto_level
    from focus_rs.structure import choose_threshold

    tested = pvalues[np.isfinite(pvalues)]
    if rule == "as run":
        return float(result["threshold"])
    if rule == "n-aware":
        return large_n_auto_level(int(result["size"]))
    if rule == "bonferroni 0.05":
        return 0.05 / max(tested.size, 1)
    kind, level = rule.split()
    return choose_threshold(tested, (cast(Literal["fdr", "alpha"], kind), float(level)))


def threshold_rule_rows(results: list[dict[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    """Every `THRESHOLD_RULES` rule applied to the stored p-values of each structure result (a
    mask is p <= p*, so a rule's mask follows from the p-values alone): per (dataset, method, n,
    true-mask kind) the accuracy mean +- std over seeds and the mean false and missed edges.
    Results without p-values (LNCM) are left out. Returns the markdown lines and the CSV rows."""
    from focus_rs.envs import true_mask
    from focus_rs.structure import structure_accuracy

    with_p = [r for r in results if r.get("pvalues") is not None and r.get("threshold") is not None]
    if not with_p:
        return [], []
    groups: dict[tuple[str, str, int, str], list[dict[str, Any]]] = defaultdict(list)
    truths: dict[tuple[str, str], np.ndarray | None] = {}
    for r in with_p:
        for kind in ("exact", "effective"):
            key = (r["env_id"], kind)
            if key not in truths:
                try:
                    truths[key] = np.asarray(true_mask(r["env_id"], kind), dtype=bool)
                except (ValueError, KeyError, OSError):
                    truths[key] = None
            truth = truths[key]
            if truth is None or truth.shape != np.shape(r["pvalues"]):
                continue
            exact = truths[(r["env_id"], "exact")]
            if kind == "effective" and exact is not None and np.array_equal(truth, exact):
                continue
            groups[(r["dataset"], r["method"], int(r["size"]), kind)].append(r)
    lines = [
        "## Threshold rules on the stored p-values",
        "",
        (
            "Each rule reapplied to the same tests (a mask is p <= p*): accuracy mean +- std over seeds, "
            "F / M = mean false / missed edges per sweep; bonferroni = 0.05 / tests, n-aware = "
            "0.01 x min(1, 2000 / n); best per row in bold."
        ),
        "",
        "| dataset | method | n | mask | seeds | " + " | ".join(THRESHOLD_RULES) + " |",
        "| --- | --- | --- | --- | --- | " + " | ".join("---" for _ in THRESHOLD_RULES) + " |",
    ]
    rows: list[dict[str, Any]] = []
    ordered = sorted(groups.items(), key=lambda kv: (kv[0][0], _order_key(kv[0][1]), kv[0][2], kv[0][3]))
    for (dataset, method, n, kind), group in ordered:
        truth = truths[(group[0]["env_id"], kind)]
        assert truth is not None
        pvalue_matrices = [np.asarray(r["pvalues"], dtype=float) for r in group]
        stats = []
        for rule in THRESHOLD_RULES:
            acc, false, missed = [], [], []
            for r, pvalues in zip(group, pvalue_matrices, strict=True):
                mask = pvalues <= _rule_threshold(rule, pvalues, r)
                acc.append(structure_accuracy(mask, truth))
                false.append(int(np.sum(mask & ~truth)))
                missed.append(int(np.sum(~mask & truth)))
            stats.append((float(np.mean(acc)), float(np.std(acc)), float(np.mean(false)), float(np.mean(missed))))
            rows.append(
                {
                    "dataset": dataset,
                    "method": method,
                    "n": n,
                    "truth": kind,
                    "seeds": len(group),
                    "rule": rule,
                    "accuracy_mean": stats[-1][0],
                    "accuracy_std": stats[-1][1],
                    "false_edges_mean": stats[-1][2],
                    "missed_edges_mean": stats[-1][3],
                }
            )
        best = max(mean for mean, _, _, _ in stats)
        cells = [
            (f"**{mean:.3f} +- {std:.3f}**" if mean == best else f"{mean:.3f} +- {std:.3f}")
            + f" (F {f:.1f}, M {m:.1f})"
            for mean, std, f, m in stats
        ]
        lines.append(f"| {dataset} | {method} | {n} | {kind} | {len(group)} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines, rows


def _structure_summary(rows: list[dict[str, Any]], n_results: int) -> list[str]:
    """The README table of a structure experiment: (dataset, mask kind, method) x n, accuracy mean
    +- std over seeds, and the smallest n where every seed gives the same mask at accuracy >= 0.95."""
    sizes = sorted({int(r["n"]) for r in rows})
    lines = [
        "| dataset | mask | method | " + " | ".join(f"n = {n:,}" for n in sizes) + " | efficient at |",
        "| --- | --- | --- | " + " | ".join("---" for _ in sizes) + " | --- |",
    ]
    groups: dict[tuple[str, str, str], dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in rows:
        groups[(r["dataset"], r["truth"], r["method"])][int(r["n"])] = r
    ordered = sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], _order_key(kv[0][2])))
    for (dataset, truth, method), by_n in ordered:
        cells = []
        efficient = None
        for n in sizes:
            if n not in by_n:
                cells.append("")
                continue
            r = by_n[n]
            dagger = " †" if r["flags"] else ""
            cells.append(f"{r['accuracy_mean']:.3f} +- {r['accuracy_std']:.3f} ({r['seeds']}){dagger}")
            if efficient is None and r["efficient"]:
                efficient = n
        label = _LABELS.get(method, method)
        at = "no n" if efficient is None else f"{efficient:,}"
        lines.append(f"| {dataset} | {truth} | {label} | " + " | ".join(cells) + f" | {at} |")
    lines += [
        "",
        (
            f"{n_results} result files. Accuracy (share of mask cells equal to the true mask) mean +- std over "
            f"seeds (seeds); efficient at = the smallest n with the same mask in every seed and accuracy >= 0.95; "
            f"{_DAGGER_NOTE}"
        ),
    ]
    return lines
