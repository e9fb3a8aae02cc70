"""Structure accuracy of `discover_structure` on the car's offline datasets, per threshold rule.

Each seed draws its own `--rows` transitions from the dataset (seeded subsample inside
`discover_structure`); every threshold rule is applied to the same p-value matrix, so the rules
are compared on identical tests. Prints a markdown table: mean +- std of the accuracy over seeds
(share of the 42 cells equal to the spec's ground truth) and the mean number of edges (truth: 14).

    python scripts/research/structure_on_datasets.py --rows 1000 --seeds 5
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

import focus_rs
from focus_rs.data import load_dataset, make_dataset
from focus_rs.envs import true_mask

RULES: dict[str, object] = {"gap": "gap", "alpha 0.01": 0.01, "alpha 0.05": 0.05, "fdr 0.05": ("fdr", 0.05), "fdr 0.1": ("fdr", 0.1)}


@dataclass
class StructureOnDatasetsConfig:
    """Options of this script.

    Attributes:
        kinds: dataset kinds of the car (built with `make_dataset` if not stored locally).
        rows: transitions per structure fit (the `max_samples` subsample).
        seeds: number of seeds (subsample seeds 0..seeds-1).
        kernel_width: `discover_structure`'s kernel_width.
    """

    kinds: tuple[str, ...] = ("random", "medium", "medium-replay")
    rows: int = 1000
    seeds: int = 5
    kernel_width: str = "auto"


def car_dataset(kind: str):
    try:
        return load_dataset(f"focus_rs/car-{kind}-v0")
    except (FileNotFoundError, ValueError, KeyError):
        return make_dataset("car", kind, size=100_000, seed=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = StructureOnDatasetsConfig()
    parser.add_argument("--rows", type=int, default=defaults.rows)
    parser.add_argument("--seeds", type=int, default=defaults.seeds)
    parser.add_argument("--kernel-width", default=defaults.kernel_width)
    parser.add_argument("--kinds", nargs="+", default=list(defaults.kinds))
    args = parser.parse_args()
    cfg = StructureOnDatasetsConfig(tuple(args.kinds), args.rows, args.seeds, args.kernel_width)

    truth = true_mask("focus_rs/CarDriving-v0")
    print(f"rows={cfg.rows} seeds={cfg.seeds} kernel_width={cfg.kernel_width} rule=temporal target=next\n")
    print("| dataset | transitions | " + " | ".join(RULES) + " |")
    print("|---|---|" + "---|" * len(RULES))
    for kind in cfg.kinds:
        ds = car_dataset(kind)
        acc = {name: [] for name in RULES}
        edges = {name: [] for name in RULES}
        for seed in range(cfg.seeds):
            s = focus_rs.discover_structure(
                ds.observations, ds.actions, ds.next_observations,
                kernel_width=cfg.kernel_width, max_samples=cfg.rows, seed=seed,
            )
            for name, rule in RULES.items():
                mask = s.pvalues <= focus_rs.choose_threshold(s.pvalues.ravel(), rule)
                acc[name].append(float(np.mean(mask == truth)))
                edges[name].append(int(mask.sum()))
        cells = [f"{np.mean(acc[n]):.3f} +- {np.std(acc[n]):.3f} ({np.mean(edges[n]):.1f} edges)" for n in RULES]
        print(f"| car-{kind} | {len(ds)} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
