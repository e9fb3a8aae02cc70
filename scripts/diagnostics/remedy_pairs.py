"""A remedy against the table it pairs with: per-seed scores and the paired differences, from result files.

A remedy experiment (e.g. ``experiments/remedy_data_median.toml``) changes one option and keeps
everything else of a table's cells, so each of its cells pairs with the table's cell of the same
method, dataset and seed. For every method this prints, per seed, the final normalised score
with and without the remedy, the mean over the last ``--last`` epochs and how many of those
epochs scored below ``--dip``; then, over ``--seeds`` (the fresh seeds: leave out the seeds the
remedy was chosen on), the paired differences (remedy minus table) with

* a 95% percentile bootstrap interval of their mean (`scipy.stats.bootstrap`, paired resampling
  of seeds, ``--resamples`` resamples, ``--seed``); with a handful of seeds it only spans the
  means of resampled seeds, so it is narrower than the uncertainty it stands for;
* the exact two-sided Wilcoxon signed-rank p-value (`scipy.stats.wilcoxon`) and the sign test
  (`scipy.stats.binomtest` on the signs, zero differences dropped): with n pairs no p-value is
  below 2 / 2**n, so 4 seeds cannot reach 0.05 (0.125 at best).

Nothing is trained; only the committed result files are read.

Usage:
    python scripts/diagnostics/remedy_pairs.py results/remedy-data-median results/table2 \\
        --seeds 101 102 103 104 --json remedy_pairs.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats


def load_cells(results: Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """Every policy result file of a results directory, by (method, dataset, seed)."""
    if not results.is_dir():
        raise FileNotFoundError(f"{results} is not a results directory")
    cells = {}
    for path in sorted(results.glob("*.json")):
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or data.get("kind") != "policy":
            continue  # equivalences.json and other experiments' kinds
        for key in ("method", "dataset", "seed", "final", "curve"):
            if key not in data:
                raise ValueError(f"{path} is a policy result file without {key!r}")
        cells[(str(data["method"]), str(data["dataset"]), int(data["seed"]))] = data
    if not cells:
        raise ValueError(f"{results} holds no policy result files")
    return cells


def cell_scores(cell: dict[str, Any], last: int, dip: float) -> dict[str, float]:
    """The final normalised score, and the last ``last`` epochs' mean and number below ``dip``."""
    curve = [float(row["normalized_mean"]) for row in cell["curve"]]
    tail = np.asarray(curve[-last:])
    return {
        "final": float(cell["final"]["normalized_mean"]),
        "last_mean": float(tail.mean()),
        "last_dips": int((tail < dip).sum()),
        "epochs": len(curve),
    }


def paired_summary(differences: list[float], resamples: int, seed: int) -> dict[str, Any]:
    """Mean of paired differences with its bootstrap interval, Wilcoxon and sign-test p-values."""
    diff = np.asarray(differences, dtype=np.float64)
    out: dict[str, Any] = {"n": int(diff.size), "differences": diff.tolist(), "mean": float(diff.mean())}
    out["median"] = float(np.median(diff))
    nonzero = diff[diff != 0]
    out["positive"], out["negative"] = int((nonzero > 0).sum()), int((nonzero < 0).sum())
    if diff.size >= 2 and np.ptp(diff) > 0:
        boot = stats.bootstrap(
            (diff,),
            np.mean,
            n_resamples=resamples,
            confidence_level=0.95,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
        out["mean_ci95"] = [float(boot.confidence_interval.low), float(boot.confidence_interval.high)]
    else:
        out["mean_ci95"] = None  # one seed, or every difference equal: nothing to resample
    if nonzero.size >= 1:
        out["wilcoxon_p"] = float(stats.wilcoxon(nonzero, alternative="two-sided", method="exact").pvalue)
        out["sign_test_p"] = float(stats.binomtest(out["positive"], nonzero.size, 0.5).pvalue)
    else:
        out["wilcoxon_p"] = out["sign_test_p"] = None
    return out


def compare(
    remedy: dict[tuple[str, str, int], dict[str, Any]],
    table: dict[tuple[str, str, int], dict[str, Any]],
    seeds: list[int] | None,
    last: int,
    dip: float,
    resamples: int,
    seed: int,
) -> dict[str, Any]:
    """Per (method, dataset): every paired seed's scores, and the paired differences over ``seeds``."""
    groups: dict[str, Any] = {}
    for method, dataset, cell_seed in sorted(remedy):
        key = (method, dataset, cell_seed)
        if key not in table:
            continue  # a remedy cell the table does not have: no pair
        group = groups.setdefault(f"{method} {dataset}", {"method": method, "dataset": dataset, "seeds": {}})
        group["seeds"][cell_seed] = {
            "remedy": cell_scores(remedy[key], last, dip),
            "table": cell_scores(table[key], last, dip),
        }
    if not groups:
        raise ValueError("no remedy cell has a table cell of the same method, dataset and seed")
    for group in groups.values():
        chosen = [s for s in sorted(group["seeds"]) if seeds is None or s in seeds]
        group["fresh_seeds"] = chosen
        if seeds is not None:
            group["missing_seeds"] = [s for s in seeds if s not in group["seeds"]]
        for score in ("final", "last_mean"):
            diffs = [group["seeds"][s]["remedy"][score] - group["seeds"][s]["table"][score] for s in chosen]
            group[f"paired_{score}"] = paired_summary(diffs, resamples, seed) if diffs else None
    return groups


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(groups: dict[str, Any], last: int, dip: float) -> str:
    lines = [
        f"| method | seed | final, remedy / table | last {last} epochs' mean, remedy / table "
        f"| epochs below {dip:g} of the last {last}, remedy / table |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, group in groups.items():
        for s, pair in sorted(group["seeds"].items()):
            r, t = pair["remedy"], pair["table"]
            lines.append(
                f"| {name} | {s} | {r['final']:.1f} / {t['final']:.1f} | {r['last_mean']:.1f} / {t['last_mean']:.1f} "
                f"| {r['last_dips']} / {t['last_dips']} |"
            )
    lines += [
        "",
        "| method | score | seeds | paired differences (remedy - table) | mean [95% bootstrap CI] | "
        "+ / - | Wilcoxon p | sign test p |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, group in groups.items():
        for score in ("final", "last_mean"):
            p = group[f"paired_{score}"]
            if p is None:
                continue
            ci = p["mean_ci95"]
            lines.append(
                f"| {name} | {score} | {' '.join(map(str, group['fresh_seeds']))} | "
                f"{', '.join(f'{d:+.2f}' for d in p['differences'])} | {p['mean']:+.1f} "
                f"[{_fmt(ci[0]) if ci else '-'}, {_fmt(ci[1]) if ci else '-'}] | {p['positive']} / {p['negative']} | "
                f"{_fmt(p['wilcoxon_p'], 3)} | {_fmt(p['sign_test_p'], 3)} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("remedy", help="the remedy experiment's results directory")
    parser.add_argument("table", help="the results directory of the table it pairs with")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="the fresh seeds (default: every pair)")
    parser.add_argument("--last", type=int, default=10, help="epochs at the end of the curve (default: %(default)s)")
    parser.add_argument(
        "--dip", type=float, default=95.0, help="a late epoch below this is a dip (default: %(default)s)"
    )
    parser.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap's generator")
    parser.add_argument("--json", default=None, help="also write the full report here")
    args = parser.parse_args(argv)
    if args.last < 1 or args.resamples < 1:
        print("error: --last and --resamples must be >= 1", file=sys.stderr)
        return 2
    try:
        groups = compare(
            load_cells(Path(args.remedy)),
            load_cells(Path(args.table)),
            args.seeds,
            args.last,
            args.dip,
            args.resamples,
            args.seed,
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(markdown(groups, args.last, args.dip))
    if args.json is not None:
        Path(args.json).write_text(json.dumps(groups, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
