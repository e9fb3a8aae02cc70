"""The FOCUS paper's Table 1 (structure accuracy, robustness, efficiency) on Toy Car Driving.

    python scripts/research/structure_table.py [--quick] [--sizes 250 500 1000 2000] [--seeds 5]
                                      [--max-condition-n 2000] [--json out.json]

Methods (the paper's Table 1 baselines and ablations):
- FOCUS: `discover_structure(test="kci", rule="temporal", threshold="auto")`;
- LNCM: `focus_rs.baselines.learn_structure_lncm` (default `LNCMConfig`);
- FOCUS(-KCI): `test="fisherz"`, rule "temporal";
- FOCUS(-CONDITION): `test="kci"`, `rule="all"`.

Data: for seed k, the `random` car dataset of seed k (`focus_rs.data.make_dataset("car",
"random", max(sizes), k)`); size n uses its first n transitions, so the sizes are nested. Every
sweep sees all n rows (`max_samples=n`, one sweep, no subsample votes). Truth:
`env.unwrapped.true_mask` (7 x 6, 14 edges).

Measures (over the seeds, per method and n): accuracy = share of the 42 cells equal to the truth
(mean, std, variance = the paper's robustness); stable = every seed gives the same mask;
efficiency = the smallest n of the grid at which the masks are stable and every seed's accuracy
is >= `efficiency_accuracy` ("not reached" otherwise). Table 1 is printed at the largest n where
all methods ran. A second table applies each threshold rule (gap, alpha 0.01, alpha 0.05, fdr
0.05) to the same FOCUS p-value matrices (`focus_rs.choose_threshold`).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, field

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

#: FOCUS threshold rules compared on the same p-values: label -> `threshold` argument.
THRESHOLD_RULES: dict[str, object] = {
    "gap": "gap",
    "alpha 0.01": ("alpha", 0.01),
    "alpha 0.05": ("alpha", 0.05),
    "fdr 0.05": ("fdr", 0.05),
}
METHODS = ("FOCUS", "LNCM", "FOCUS(-KCI)", "FOCUS(-CONDITION)")
#: discover_structure options of the KCI/Fisher-z methods.
SWEEP_OPTIONS = {
    "FOCUS": {"test": "kci", "rule": "temporal"},
    "FOCUS(-KCI)": {"test": "fisherz", "rule": "temporal"},
    "FOCUS(-CONDITION)": {"test": "kci", "rule": "all"},
}


@dataclass
class StructureTableConfig:
    """Options of the Table 1 script."""

    #: Transitions per dataset, ascending (the efficiency grid).
    sizes: list[int] = field(default_factory=lambda: [250, 500, 1000, 2000])
    #: Seeds per cell (dataset seed = sweep seed = LNCM seed).
    seeds: int = 5
    #: FOCUS(-CONDITION) is run only up to this n (its sweep costs ~6x FOCUS's); larger n print
    #: "not run".
    max_condition_n: int = 2000
    #: Per-seed accuracy that counts as "accurate" for the efficiency.
    efficiency_accuracy: float = 0.95
    #: LNCM rounds (alternations); None keeps `LNCMConfig`'s default.
    lncm_rounds: int | None = None
    #: Threads of the KCI sweep (None = all cores).
    n_jobs: int | None = None
    #: Write every per-seed result to this JSON file (None: do not).
    json_path: str | None = None
    #: Methods to run (a subset of METHODS); None = all.
    methods: list[str] | None = None
    #: `kernel_width` of the KCI sweeps ("auto" = the project default, "empirical" = the reference).
    kernel_width: str = "auto"


def quick_config() -> StructureTableConfig:
    """--quick: two small sizes and a shorter LNCM run (< 3 min on 2 cores)."""
    return StructureTableConfig(sizes=[250, 500], lncm_rounds=30)


def car_datasets(seeds: int, size: int) -> list[dict[str, np.ndarray]]:
    """The random car dataset of each seed (states, actions, next_states)."""
    from focus_rs.data import make_dataset

    out = []
    for seed in range(seeds):
        ds = make_dataset("car", "random", size, seed)
        out.append({"states": ds.observations, "actions": ds.actions, "next_states": ds.next_observations})
    return out


def run(config: StructureTableConfig) -> dict:
    """Every (method, n, seed) fit; returns the per-seed records and the true mask."""
    import gymnasium
    import torch

    import focus_rs
    from focus_rs.baselines import LNCMConfig, learn_structure_lncm

    torch.set_num_threads(1)
    env = gymnasium.make("focus_rs/CarDriving-v0")
    truth = env.unwrapped.true_mask
    env.close()
    sizes = sorted(config.sizes)
    data = car_datasets(config.seeds, sizes[-1])
    lncm_config = LNCMConfig() if config.lncm_rounds is None else LNCMConfig(rounds=config.lncm_rounds)
    records: list[dict] = []
    for n in sizes:
        for seed, full in enumerate(data):
            part = {key: value[:n] for key, value in full.items()}
            for method in config.methods or METHODS:
                if method == "FOCUS(-CONDITION)" and n > config.max_condition_n:
                    continue
                start = time.perf_counter()
                record: dict = {"method": method, "n": n, "seed": seed}
                if method == "LNCM":
                    result = learn_structure_lncm(**part, config=lncm_config, seed=seed)
                    mask = result.mask
                    record["edge_probability"] = np.round(result.edge_probability, 4).tolist()
                else:
                    structure = focus_rs.discover_structure(
                        **part, **SWEEP_OPTIONS[method], max_samples=max(n, 2000), seed=seed, n_jobs=config.n_jobs,
                        kernel_width=config.kernel_width,
                    )
                    mask = structure.mask
                    record["threshold"] = structure.threshold
                    if method == "FOCUS":
                        record["rules"] = {}
                        for label, rule in THRESHOLD_RULES.items():
                            p_star = focus_rs.choose_threshold(structure.pvalues, rule)
                            rule_mask = structure.pvalues <= p_star
                            record["rules"][label] = {"mask": rule_mask.tolist(), "accuracy": float(np.mean(rule_mask == truth))}
                record["seconds"] = time.perf_counter() - start
                record["mask"] = np.asarray(mask, dtype=bool).tolist()
                record["accuracy"] = float(np.mean(np.asarray(mask) == truth))
                records.append(record)
                print(f"  {method:18s} n={n:5d} seed={seed} acc={record['accuracy']:.3f} ({record['seconds']:.1f}s)", flush=True)
    return {"config": asdict(config), "truth": truth.tolist(), "records": records}


def summarise(records: list[dict], config: StructureTableConfig, key: str = "method") -> dict:
    """Per (label, n): seeds, mean, std, variance, stable, accurate, mean edges, mean seconds."""
    cells: dict[tuple[str, int], list[dict]] = {}
    for record in records:
        cells.setdefault((record[key], record["n"]), []).append(record)
    summary = {}
    for (label, n), group in cells.items():
        accuracies = np.array([r["accuracy"] for r in group])
        masks = [np.array(r["mask"]) for r in group]
        summary[(label, n)] = {
            "seeds": len(group),
            "mean": float(accuracies.mean()),
            "std": float(accuracies.std()),
            "var": float(accuracies.var()),
            "stable": all(np.array_equal(masks[0], m) for m in masks[1:]),
            "accurate": bool((accuracies >= config.efficiency_accuracy).all()),
            "edges": float(np.mean([m.sum() for m in masks])),
            "seconds": float(np.mean([r.get("seconds", 0.0) for r in group])),
        }
    return summary


def efficiency(summary: dict, label: str, sizes: list[int], seeds: int) -> str:
    """Smallest n with a stable, accurate structure on every seed, or "not reached (<= max n)"."""
    ran = [n for n in sorted(sizes) if (label, n) in summary]
    for n in ran:
        cell = summary[(label, n)]
        if cell["seeds"] == seeds and cell["stable"] and cell["accurate"]:
            return str(n)
    return f"not reached (n <= {max(ran)})" if ran else "not run"


def rule_records(records: list[dict]) -> list[dict]:
    """The FOCUS records re-labelled once per threshold rule."""
    out = []
    for record in records:
        if record["method"] != "FOCUS":
            continue
        for label, rule in record["rules"].items():
            out.append({"rule": label, "n": record["n"], "seed": record["seed"], **rule})
    return out


def print_tables(result: dict, config: StructureTableConfig) -> None:
    """Markdown: Table 1, the per-size grid, the FOCUS threshold-rule breakdown."""
    records = result["records"]
    methods = list(config.methods or METHODS)
    sizes = sorted(config.sizes)
    summary = summarise(records, config)
    common = [n for n in sizes if all((m, n) in summary for m in methods)]
    table_n = max(common)
    print(f"\n### Table 1 (Toy Car Driving, random data, n = {table_n}, {config.seeds} seeds)\n")
    print("| index | " + " | ".join(methods) + " |")
    print("|---|" + "---|" * len(methods))
    row = lambda name, fmt: print(f"| {name} | " + " | ".join(fmt(summary[(m, table_n)]) for m in methods) + " |")  # noqa: E731
    row("accuracy (mean)", lambda c: f"{c['mean']:.3f}")
    row("robustness (variance)", lambda c: f"{c['var']:.4f}")
    row("std", lambda c: f"{c['std']:.3f}")
    row("edges (truth 14)", lambda c: f"{c['edges']:.1f}")
    row("same mask on all seeds", lambda c: "yes" if c["stable"] else "no")
    print(
        f"| efficiency (samples; stable and acc >= {config.efficiency_accuracy}) | "
        + " | ".join(efficiency(summary, m, sizes, config.seeds) for m in methods)
        + " |"
    )
    print("\n### Accuracy by method and n\n")
    print("| method | n | seeds | mean | std | variance | stable | mean edges | s / fit |")
    print("|---|---|---|---|---|---|---|---|---|")
    for method in methods:
        for n in sizes:
            if (method, n) not in summary:
                print(f"| {method} | {n} | 0 | not run | | | | | |")
                continue
            c = summary[(method, n)]
            print(
                f"| {method} | {n} | {c['seeds']} | {c['mean']:.3f} | {c['std']:.3f} | {c['var']:.4f} | "
                f"{'yes' if c['stable'] else 'no'} | {c['edges']:.1f} | {c['seconds']:.1f} |"
            )
    if "FOCUS" not in methods:
        return
    by_rule = summarise(rule_records(records), config, key="rule")
    print("\n### FOCUS (kci, temporal) by threshold rule, same p-values\n")
    print("| rule | n | seeds | mean | std | stable | mean edges | efficiency |")
    print("|---|---|---|---|---|---|---|---|")
    for label in THRESHOLD_RULES:
        for n in sizes:
            c = by_rule[(label, n)]
            print(
                f"| {label} | {n} | {c['seeds']} | {c['mean']:.3f} | {c['std']:.3f} | "
                f"{'yes' if c['stable'] else 'no'} | {c['edges']:.1f} | {efficiency(by_rule, label, sizes, config.seeds)} |"
            )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="sizes 250 500, shorter LNCM (< 3 min)")
    parser.add_argument("--sizes", type=int, nargs="+", help="transitions per dataset (the efficiency grid)")
    parser.add_argument("--seeds", type=int, help="seeds per cell (default 5)")
    parser.add_argument("--max-condition-n", type=int, help="largest n for FOCUS(-CONDITION)")
    parser.add_argument("--lncm-rounds", type=int, help="LNCM rounds (default: LNCMConfig's)")
    parser.add_argument("--n-jobs", type=int, help="threads of the KCI sweep (default: all)")
    parser.add_argument("--json", dest="json_path", help="write the per-seed records here")
    parser.add_argument("--methods", nargs="+", choices=METHODS, help="run only these methods")
    parser.add_argument("--kernel-width", help='kernel_width of the KCI sweeps (default "auto")')
    args = parser.parse_args(argv)
    config = quick_config() if args.quick else StructureTableConfig()
    for name in ("sizes", "seeds", "max_condition_n", "lncm_rounds", "n_jobs", "json_path", "methods", "kernel_width"):
        value = getattr(args, name)
        if value is not None:
            setattr(config, name, value)
    if not config.sizes or min(config.sizes) < 50:
        raise ValueError(f"--sizes must be transitions counts >= 50, got {config.sizes}")
    if config.seeds < 2:
        raise ValueError(f"--seeds must be >= 2 (robustness is a variance over seeds), got {config.seeds}")
    if config.max_condition_n < min(config.sizes):
        raise ValueError(f"--max-condition-n ({config.max_condition_n}) is below every size {config.sizes}")
    start = time.perf_counter()
    result = run(config)
    print_tables(result, config)
    print(f"\nwall time {time.perf_counter() - start:.0f} s")
    if config.json_path:
        with open(config.json_path, "w") as handle:
            json.dump(result, handle)


if __name__ == "__main__":
    main()
