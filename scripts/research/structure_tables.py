"""Structure accuracy on the six offline datasets and the threshold study, from stored p-values.

One sweep gives one p-value matrix, and every threshold rule is a function of that matrix alone, so
each sweep runs once and is stored (one small JSON file per sweep under --out); the rules are then
compared offline on identical tests (`report`).

    python scripts/research/structure_tables.py datasets  --out DIR [--envs car pendulum] [--seeds 0 1 2 3 4]
    python scripts/research/structure_tables.py residual  --out DIR [--datasets car-random car-medium-replay]
                                                          [--rows 20000] [--seeds 0 1 2]
    python scripts/research/structure_tables.py synthetic --out DIR [--systems vehicle chain lag1]
                                                          [--sizes 2000 20000] [--seeds 0 1 2 3 4]
    python scripts/research/structure_tables.py report    --out DIR [--markdown FILE]

`datasets`: the pipeline's structure step as `focus-rs train` runs it with a preset's defaults
(`focus_rs.algos.stages.discover_mask` with `StructureSettings()`: a seeded random subset of
max_samples = 2000 transitions, one exact sweep, seed `derive_seed(k, "structure")` for run seed
k), on focus_rs/{car,pendulum}-{random,medium,medium-replay}-v0. Accuracy against every true-mask
kind of the env (the pendulum's "exact" and "effective").

`residual`: `discover_structure(..., large_n="residual")` on the first --rows transitions (all of
them when the dataset is smaller), with the dataset's episode starts (from terminals/timeouts).

`synthetic`: systems with known graphs, n rows each; n <= 2000 runs the exact sweep on all rows,
n > 2000 the residual route (with the rollouts' episode starts). "vehicle" (5 states, 2 actions,
a feedback policy that steers towards the origin) and "chain" (4 states, 1 action) are
`scripts/research/synthetic.temporal_system`; "lag1" is `lag1_process` below.

Each record holds the p-values, the mask the sweep's own rule (`auto`) gave, the true mask(s), the
seconds of the sweep and the load average before and after it. Existing records are kept (a run
that was cut off resumes where it stopped).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

DATASET_KINDS = ("random", "medium", "medium-replay")
#: The exact sweep's row count in the presets (`StructureSettings.max_samples`).
PRESET_MAX_SAMPLES = 2000


def n_scaled_alpha(n_rows: int, base: float = 0.01, reference_rows: int = PRESET_MAX_SAMPLES) -> float:
    """The n-aware level compared below: alpha = base * min(1, reference_rows / n).

    Why this form: a null cell's p-value is uniform whatever n, so a fixed alpha keeps making
    alpha * (null cells) false edges per sweep however many rows are used, while a true edge's
    p-value falls roughly like exp(-c n) once the test has power. Shrinking alpha like 1 / n
    therefore buys fewer false edges at a cost in power that vanishes as n grows; at and below
    the presets' 2000 rows it is alpha 0.01, the current `auto`, unchanged.
    """
    return float(base * min(1.0, reference_rows / max(int(n_rows), 1)))


def rules_for(n_rows: int, n_tests: int) -> dict[str, Any]:
    """The threshold rules of the study: label -> `threshold` argument of `choose_threshold`."""
    return {
        "gap": "gap",
        "alpha 0.01": ("alpha", 0.01),
        "alpha 0.05": ("alpha", 0.05),
        "fdr 0.05": ("fdr", 0.05),
        "fdr 0.1": ("fdr", 0.1),
        "bonferroni 0.05": ("alpha", 0.05 / n_tests),
        "alpha 0.01 x 2000/n": ("alpha", n_scaled_alpha(n_rows)),
    }


# ------------------------------------------------------------------------------------------------
# Systems and datasets
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Problem:
    """Rows of one sweep and its true masks."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    truths: dict[str, np.ndarray]
    episode_starts: np.ndarray | None


def lag1_process(rng: np.random.Generator, n: int) -> Problem:
    """A lag-1 structural causal process in the form of Tigramite's `structural_causal_process`
    (X_j(t) = sum over parents of c * f(X_i(t - 1)) + noise, one long stationary series, no actions):

        X0' = 0.7 X0 + e
        X1' = 0.6 X1 + 0.5 X0 + e
        X2' = 0.5 X2 + 0.4 f(X1) + e,        f(x) = x + x^2 exp(-x^2 / 20)
        X3' = 0.6 X3 - 0.3 X0 + 0.1 X2 + e   (0.1: the weak link)
        X4' = 0.4 X4 + 0.3 tanh(2 X3) + e

    e ~ N(0, 1) independent. The first 500 steps are a burn-in and dropped.
    """
    burn = 500
    x = np.zeros((n + burn + 1, 5))
    noise = rng.normal(size=x.shape)
    for t in range(1, x.shape[0]):
        p = x[t - 1]
        f1 = p[1] + p[1] ** 2 * np.exp(-(p[1] ** 2) / 20.0)
        x[t, 0] = 0.7 * p[0] + noise[t, 0]
        x[t, 1] = 0.6 * p[1] + 0.5 * p[0] + noise[t, 1]
        x[t, 2] = 0.5 * p[2] + 0.4 * f1 + noise[t, 2]
        x[t, 3] = 0.6 * p[3] - 0.3 * p[0] + 0.1 * p[2] + noise[t, 3]
        x[t, 4] = 0.4 * p[4] + 0.3 * np.tanh(2.0 * p[3]) + noise[t, 4]
    series = x[burn:]
    mask = np.eye(5, dtype=bool)
    for parent, child in ((0, 1), (1, 2), (0, 3), (2, 3), (3, 4)):
        mask[parent, child] = True
    return Problem(series[:-1], np.zeros((n, 0)), series[1:], {"exact": mask}, None)


def synthetic_problem(system: str, n: int, seed: int) -> Problem:
    """Rows of a synthetic system (seeded; `system` as in the module docstring)."""
    rng = np.random.Generator(np.random.PCG64(seed))
    if system == "lag1":
        return lag1_process(rng, n)
    from synthetic import temporal_system

    horizon = {"vehicle": 100, "chain": 50}[system]
    sys_ = temporal_system(rng, n, system)
    return Problem(
        sys_.states, sys_.actions, sys_.next_states, {"exact": sys_.true_mask}, np.arange(0, n, horizon, dtype=np.int64)
    )


def dataset_truths(env_id: str, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """Every true-mask kind the env has at this shape (the pipeline's own lookup)."""
    from focus_rs.algos.stages import true_mask_or_none
    from focus_rs.envs import MASK_KINDS

    out = {}
    for kind in MASK_KINDS:
        truth = true_mask_or_none(env_id, kind)
        if truth is not None and truth.shape == shape:
            out[kind] = truth
    return out


def episode_starts_of(terminals: np.ndarray, timeouts: np.ndarray, n_rows: int) -> np.ndarray:
    """First row of each episode among the first n_rows (episodes end at a terminal or a timeout)."""
    ends = np.flatnonzero((terminals | timeouts)[: n_rows - 1])
    return np.concatenate([[0], ends + 1]).astype(np.int64)


# ------------------------------------------------------------------------------------------------
# Records
# ------------------------------------------------------------------------------------------------


def load_average() -> list[float]:
    return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]


def record_path(out: Path, group: str, name: str, n: int, seed: int) -> Path:
    return out / group / f"{name}__n{n}__s{seed}.json"


def run_and_store(path: Path, meta: dict[str, Any], sweep: Callable[[], Any], truths: dict[str, np.ndarray]) -> None:
    """Runs one sweep (unless its record exists) and writes its record atomically."""
    if path.exists():
        print(f"kept {path}", flush=True)
        return
    before = load_average()
    start = time.perf_counter()
    structure = sweep()
    seconds = time.perf_counter() - start
    record = dict(meta)
    record.update(
        pvalues=np.asarray(structure.pvalues, dtype=float).tolist(),
        mask=np.asarray(structure.mask, dtype=int).tolist(),
        threshold=float(structure.threshold),
        route=str(structure.options.get("large_n")),
        rows_used=int(structure.samples_per_sweep),
        effective_samples=float(getattr(structure, "effective_samples", structure.samples_per_sweep)),
        truths={kind: np.asarray(t, dtype=int).tolist() for kind, t in truths.items()},
        seconds=seconds,
        load_before=before,
        load_after=load_average(),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record))
    tmp.replace(path)
    acc = {k: float(np.mean(np.asarray(structure.mask) == t)) for k, t in truths.items()}
    print(f"{path.name}: {seconds:.1f} s, load {before[0]:.2f}, accuracy {acc}", flush=True)


def pipeline_structure(arrays: dict[str, np.ndarray], settings: Any, seed: int) -> Any:
    """The CausalStructure of the pipeline's stage 1 on `arrays` with run-derived `seed`."""
    from focus_rs.algos.stages import discover_mask

    return discover_mask(arrays, settings, seed)[1]


def run_datasets(out: Path, envs: Sequence[str], kinds: Sequence[str], seeds: Sequence[int]) -> None:
    from focus_rs.algos.config import StructureSettings
    from focus_rs.algos.stages import training_arrays
    from focus_rs.data import load_dataset
    from focus_rs.utils.seeding import derive_seed

    settings = StructureSettings()
    for env in envs:
        for kind in kinds:
            name = f"{env}-{kind}"
            ds = load_dataset(f"focus_rs/{name}-v0")
            arrays = training_arrays(ds)
            shape = (ds.obs_dim + ds.act_dim, ds.obs_dim)
            truths = dataset_truths(str(ds.metadata["env_id"]), shape)
            n = min(settings.max_samples, arrays["observations"].shape[0])
            for seed in seeds:
                meta = {"group": "datasets", "name": name, "seed": seed, "n": n, "dataset_rows": len(ds)}
                sweep = partial(pipeline_structure, arrays, settings, derive_seed(seed, "structure"))
                run_and_store(record_path(out, "datasets", name, n, seed), meta, sweep, truths)


def run_residual(out: Path, names: Sequence[str], rows: int, seeds: Sequence[int]) -> None:
    import focus_rs
    from focus_rs.data import load_dataset

    for name in names:
        ds = load_dataset(f"focus_rs/{name}-v0")
        n = min(rows, len(ds))
        shape = (ds.obs_dim + ds.act_dim, ds.obs_dim)
        truths = dataset_truths(str(ds.metadata["env_id"]), shape)
        starts = episode_starts_of(ds.terminals, ds.timeouts, n)
        s, a, s2 = (np.asarray(v[:n], dtype=np.float64) for v in (ds.observations, ds.actions, ds.next_observations))
        for seed in seeds:
            meta = {"group": "residual", "name": name, "seed": seed, "n": n, "dataset_rows": len(ds)}
            sweep = partial(
                focus_rs.discover_structure, s, a, s2, large_n="residual", episode_starts=starts, seed=seed, n_jobs=1
            )
            run_and_store(record_path(out, "residual", name, n, seed), meta, sweep, truths)


def run_synthetic(out: Path, systems: Sequence[str], sizes: Sequence[int], seeds: Sequence[int]) -> None:
    import focus_rs

    for n in sizes:
        for system in systems:
            for seed in seeds:
                meta = {"group": "synthetic", "name": system, "seed": seed, "n": n}
                problem = synthetic_problem(system, n, seed)
                large = n > PRESET_MAX_SAMPLES

                def sweep(p: Problem = problem, seed: int = seed, large: bool = large) -> Any:
                    return focus_rs.discover_structure(
                        p.states,
                        p.actions,
                        p.next_states,
                        seed=seed,
                        n_jobs=1,
                        large_n="residual" if large else "auto",
                        episode_starts=p.episode_starts if large else None,
                    )

                run_and_store(record_path(out, "synthetic", system, n, seed), meta, sweep, problem.truths)


# ------------------------------------------------------------------------------------------------
# Offline threshold study
# ------------------------------------------------------------------------------------------------


def load_records(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted(out.glob("*/*.json"))]


def cell_counts(mask: np.ndarray, truth: np.ndarray) -> tuple[int, int, float]:
    """(false edges, missed edges, accuracy) of a mask against a truth."""
    false_edges = int(np.sum(mask & ~truth))
    missed = int(np.sum(~mask & truth))
    return false_edges, missed, float(np.mean(mask == truth))


def distinct_truths(record: dict[str, Any]) -> dict[str, np.ndarray]:
    """The record's true masks by kind, a kind equal to an earlier one left out (the car's
    "effective" mask is its "exact" one)."""
    out: dict[str, np.ndarray] = {}
    for kind, truth in record["truths"].items():
        truth_b = np.asarray(truth, dtype=bool)
        if not any(np.array_equal(truth_b, other) for other in out.values()):
            out[kind] = truth_b
    return out


def apply_rules(record: dict[str, Any]) -> dict[str, dict[str, tuple[int, int, float]]]:
    """kind -> rule -> (false, missed, accuracy) of every rule on the record's p-values."""
    import focus_rs

    pvalues = np.asarray(record["pvalues"], dtype=float)
    out: dict[str, dict[str, tuple[int, int, float]]] = {}
    rules = rules_for(int(record["n"]), pvalues.size)
    masks = {label: pvalues <= focus_rs.choose_threshold(pvalues, rule) for label, rule in rules.items()}
    for kind, truth in distinct_truths(record).items():
        out[kind] = {label: cell_counts(mask, truth) for label, mask in masks.items()}
    return out


def mean_interval(values: Sequence[float]) -> tuple[float, float, float, float]:
    """mean, std (ddof 1; 0 for one value) and the 95% t interval of the mean."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    mean = float(v.mean())
    if v.size < 2:
        return mean, 0.0, mean, mean
    std = float(v.std(ddof=1))
    half = float(stats.t.ppf(0.975, v.size - 1) * std / np.sqrt(v.size))
    return mean, std, mean - half, mean + half


def fmt(values: Sequence[float], digits: int = 2, upper: float = np.inf) -> str:
    """mean +- std [95% interval], the interval clipped to the values' range [0, upper]."""
    mean, std, low, high = mean_interval(values)
    low, high = max(low, 0.0), min(high, upper)
    return f"{mean:.{digits}f} +- {std:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def accuracy_table(records: list[dict[str, Any]]) -> list[str]:
    """Per dataset sweep (and residual-route sweep): seconds, load, rows, mask accuracy per kind."""
    lines = [
        "| group | dataset | rows used | seed | route | s | load | p* | edges | accuracy (exact) "
        "| accuracy (effective) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in records:
        if r["group"] not in ("datasets", "residual"):
            continue
        mask = np.asarray(r["mask"], dtype=bool)
        acc = {k: f"{np.mean(mask == t):.3f}" for k, t in distinct_truths(r).items()}
        acc.setdefault("effective", "= exact" if "effective" in r["truths"] else "-")
        lines.append(
            f"| {r['group']} | {r['name']} | {r['rows_used']} | {r['seed']} | {r['route']} | {r['seconds']:.1f} | "
            f"{r['load_before'][0]:.1f} | {r['threshold']:.3g} | {int(mask.sum())} | {acc.get('exact', '-')} | "
            f"{acc.get('effective', '-')} |"
        )
    return lines


def accuracy_summary(records: list[dict[str, Any]]) -> list[str]:
    """Per (group, dataset, mask kind): accuracy of the sweep's own mask over seeds."""
    groups: dict[tuple[str, str, int, str], list[float]] = {}
    for r in records:
        if r["group"] not in ("datasets", "residual"):
            continue
        mask = np.asarray(r["mask"], dtype=bool)
        for kind, truth in distinct_truths(r).items():
            key = (r["group"], r["name"], int(r["rows_used"]), kind)
            groups.setdefault(key, []).append(float(np.mean(mask == truth)))
    lines = [
        "| group | dataset | rows | mask | seeds | accuracy mean +- std [95% CI] | seeds at 1.000 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (group, name, rows, kind), acc in groups.items():
        perfect = sum(a == 1.0 for a in acc)
        lines.append(f"| {group} | {name} | {rows} | {kind} | {len(acc)} | {fmt(acc, 3, upper=1.0)} | {perfect} |")
    return lines


def rule_groups(
    records: list[dict[str, Any]],
) -> tuple[dict[tuple[str, int, str], list[dict[str, tuple[int, int, float]]]], dict[tuple[str, int, str], str]]:
    """(system, n, mask kind) -> per-seed rule counts, and the route of each group."""
    groups: dict[tuple[str, int, str], list[dict[str, tuple[int, int, float]]]] = {}
    route: dict[tuple[str, int, str], str] = {}
    for r in records:
        for kind, by_rule in apply_rules(r).items():
            key = (f"{r['group']}:{r['name']}", int(r["rows_used"]), kind)
            groups.setdefault(key, []).append(by_rule)
            route[key] = r["route"]
    return groups, route


def threshold_summary(records: list[dict[str, Any]]) -> list[str]:
    """One row per (system, n, mask kind), one column per rule: accuracy mean +- std over seeds and the
    mean false (F) and missed (M) edges per sweep; the best mean accuracy in bold."""
    groups, route = rule_groups(records)
    labels = list(next(iter(groups.values()))[0]) if groups else []
    lines = [
        "| system | n | route | mask | seeds | " + " | ".join(labels) + " |",
        "| --- | --- | --- | --- | --- | " + " | ".join("---" for _ in labels) + " |",
    ]
    for key, sweeps in sorted(groups.items()):
        system, n, kind = key
        means = {label: float(np.mean([s[label][2] for s in sweeps])) for label in labels}
        best = max(means.values())
        cells = []
        for label in labels:
            acc = [s[label][2] for s in sweeps]
            text = f"{np.mean(acc):.3f} +- {np.std(acc, ddof=1) if len(acc) > 1 else 0.0:.3f}"
            text = f"**{text}**" if np.isclose(means[label], best) else text
            false_e = np.mean([s[label][0] for s in sweeps])
            missed = np.mean([s[label][1] for s in sweeps])
            cells.append(f"{text} (F {false_e:.1f}, M {missed:.1f})")
        lines.append(f"| {system} | {n} | {route[key]} | {kind} | {len(sweeps)} | " + " | ".join(cells) + " |")
    return lines


def threshold_table(records: list[dict[str, Any]]) -> list[str]:
    """Per (system, n, mask kind) and rule: false and missed edges per sweep and accuracy over seeds."""
    groups, route = rule_groups(records)
    lines = [
        "| system | n | route | mask | seeds | rule | false edges | missed edges | accuracy |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, sweeps in sorted(groups.items()):
        system, n, kind = key
        best = max(np.mean([s[label][2] for s in sweeps]) for label in sweeps[0])
        for label in sweeps[0]:
            false_e = [s[label][0] for s in sweeps]
            missed = [s[label][1] for s in sweeps]
            acc = [s[label][2] for s in sweeps]
            star = " **best**" if np.isclose(np.mean(acc), best) else ""
            lines.append(
                f"| {system} | {n} | {route[key]} | {kind} | {len(sweeps)} | {label} | {fmt(false_e)} | "
                f"{fmt(missed)} | {fmt(acc, 3, upper=1.0)}{star} |"
            )
    return lines


def pooled_table(records: list[dict[str, Any]]) -> list[str]:
    """Per n band (<= 2000: exact sweep; > 2000: residual route) and rule: false, missed edges
    per sweep and accuracy pooled over every system and dataset (exact masks)."""
    bands: dict[str, list[dict[str, tuple[int, int, float]]]] = {}
    for r in records:
        by_kind = apply_rules(r)
        if "exact" not in by_kind:
            continue
        band = "n <= 2000 (exact sweep)" if int(r["rows_used"]) <= PRESET_MAX_SAMPLES else "n > 2000 (residual)"
        bands.setdefault(band, []).append(by_kind["exact"])
    lines = [
        "| n | sweeps | rule | false edges | missed edges | accuracy | accuracy - alpha 0.01's (paired) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for band, sweeps in sorted(bands.items()):
        for label in sweeps[0]:
            # Same p-values under every rule: the per-sweep difference is the fair comparison.
            diff = [s[label][2] - s["alpha 0.01"][2] for s in sweeps]
            mean, _, low, high = mean_interval(diff)
            lines.append(
                f"| {band} | {len(sweeps)} | {label} | {fmt([s[label][0] for s in sweeps])} | "
                f"{fmt([s[label][1] for s in sweeps])} | {fmt([s[label][2] for s in sweeps], 3, upper=1.0)} | "
                f"{mean:+.3f} [{low:+.3f}, {high:+.3f}] |"
            )
    return lines


def report(out: Path, markdown: Path | None) -> str:
    records = load_records(out)
    parts = [
        "## Sweeps (one row per sweep)",
        *accuracy_table(records),
        "",
        "## Accuracy over seeds (the sweep's own mask, threshold auto; 95% t intervals clipped to [0, 1])",
        *accuracy_summary(records),
        "",
        "## Threshold rules on the same p-values (accuracy mean +- std over seeds; F, M: false, missed edges)",
        *threshold_summary(records),
        "",
        "## The same, per rule (per sweep: mean +- std [95% t interval] over seeds)",
        *threshold_table(records),
        "",
        "## Pooled over systems and datasets (exact masks)",
        *pooled_table(records),
        "",
    ]
    text = "\n".join(parts)
    if markdown is not None:
        markdown.write_text(text)
    return text


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("datasets")
    p.add_argument("--envs", nargs="+", default=["car", "pendulum"], choices=["car", "pendulum"])
    p.add_argument("--kinds", nargs="+", default=list(DATASET_KINDS), choices=list(DATASET_KINDS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p = sub.add_parser("residual")
    p.add_argument("--datasets", nargs="+", default=["car-random", "car-medium-replay"])
    p.add_argument("--rows", type=int, default=20_000)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p = sub.add_parser("synthetic")
    p.add_argument("--systems", nargs="+", default=["vehicle", "chain", "lag1"], choices=["vehicle", "chain", "lag1"])
    p.add_argument("--sizes", nargs="+", type=int, default=[2000, 20_000])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p = sub.add_parser("report")
    p.add_argument("--markdown", type=Path, default=None)
    for p in sub.choices.values():
        p.add_argument("--out", type=Path, required=True, help="directory of the per-sweep records")
    args = parser.parse_args(argv)
    if args.command == "datasets":
        run_datasets(args.out, args.envs, args.kinds, args.seeds)
    elif args.command == "residual":
        run_residual(args.out, args.datasets, args.rows, args.seeds)
    elif args.command == "synthetic":
        run_synthetic(args.out, args.systems, args.sizes, args.seeds)
    else:
        print(report(args.out, args.markdown))


if __name__ == "__main__":
    main()
