"""Structure accuracy of `focus_rs.discover_structure` on systems with known graphs, for every
threshold rule and kernel width: the measurement that picks `threshold="auto"` and
`kernel_width="auto"`.

    python scripts/research/structure_accuracy.py [--quick] [--systems vehicle chain car] [--n 800]
                                         [--seeds 5] [--widths empirical gp] [--target next]

For each (system, n, kernel_width, seed) the FOCUS sweep (temporal rule) is run once; every
threshold rule is then applied to the same p-value matrix with `focus_rs.choose_threshold`, so
the rules are compared on identical tests. Accuracy = share of the (n_x x n_s) cells equal to
the truth (the paper's measure); FP/FN are counts of wrong edges / missed edges. Reported as
mean +- std over seeds.

Systems: "vehicle" and "chain" are the seeded synthetic systems of ``synthetic.temporal_system``;
"car" is Toy Car Driving (`focus_rs/CarDriving-v0`, random policy, truth
`env.unwrapped.true_mask`).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import synthetic  # noqa: E402  (this folder: Python puts a script's own folder on sys.path)

#: Threshold rules compared: label -> the `threshold` argument of discover_structure.
RULES: dict[str, object] = {
    "gap": "gap",
    "alpha 0.01": ("alpha", 0.01),
    "alpha 0.05": ("alpha", 0.05),
    "fdr 0.05": ("fdr", 0.05),
    "fdr 0.1": ("fdr", 0.1),
}


@dataclass
class StructureAccuracyConfig:
    """Options of the structure-accuracy script."""

    #: Systems: "vehicle", "chain" (synthetic) and "car" (Toy Car Driving).
    systems: list[str] = field(default_factory=lambda: ["vehicle", "chain", "car"])
    #: Transitions per dataset.
    n: int = 800
    #: Seeds per cell (dataset seed = sweep seed).
    seeds: int = 5
    #: Kernel widths compared (names accepted by discover_structure).
    widths: list[str] = field(default_factory=lambda: ["empirical", "gp"])
    #: Regression target of the sweep: "next" (s_{t+1}) or "delta" (s_{t+1} - s_t).
    target: str = "next"
    #: Threads of the sweep (None = all).
    n_jobs: int | None = None


def car_data(rng_seed: int, n: int) -> synthetic.TemporalSystem:
    """n transitions of Toy Car Driving under a seeded uniform random policy."""
    import gymnasium

    import focus_rs  # noqa: F401  (registers the environments)

    env = gymnasium.make("focus_rs/CarDriving-v0")
    env.action_space.seed(rng_seed)
    obs, _ = env.reset(seed=rng_seed)
    states, actions, next_states = [], [], []
    while len(states) < n:
        act = env.action_space.sample()
        nxt, _, terminated, truncated, _ = env.step(act)
        states.append(obs)
        actions.append(act)
        next_states.append(nxt)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
    truth = np.asarray(env.unwrapped.true_mask, dtype=bool)
    env.close()
    return synthetic.TemporalSystem(np.array(states), np.array(actions), np.array(next_states), truth, "car")


def dataset(system: str, seed: int, n: int) -> synthetic.TemporalSystem:
    if system == "car":
        return car_data(seed, n)
    return synthetic.temporal_system(np.random.default_rng([seed, 7]), n, kind=system)


def run(cfg: StructureAccuracyConfig) -> str:
    """Run the sweeps and return the markdown table."""
    import focus_rs

    rows = []
    for system in cfg.systems:
        for width in cfg.widths:
            acc = {r: [] for r in RULES}
            fp = {r: [] for r in RULES}
            fn = {r: [] for r in RULES}
            seconds = []
            for seed in range(cfg.seeds):
                data = dataset(system, seed, cfg.n)
                start = time.perf_counter()
                s = focus_rs.discover_structure(
                    data.states, data.actions, data.next_states, kernel_width=width, threshold="gap",
                    target=cfg.target, max_samples=max(cfg.n, 2000), seed=seed, n_jobs=cfg.n_jobs,
                )
                seconds.append(time.perf_counter() - start)
                p = np.asarray(s.pvalues)
                for label, rule in RULES.items():
                    mask = p <= focus_rs.choose_threshold(p, rule)
                    acc[label].append(float(np.mean(mask == data.true_mask)))
                    fp[label].append(int(np.sum(mask & ~data.true_mask)))
                    fn[label].append(int(np.sum(~mask & data.true_mask)))
            for label in RULES:
                rows.append(
                    f"| {system} | {cfg.n} | {width} | {label} | {cfg.seeds} | {np.mean(acc[label]):.3f} +- "
                    f"{np.std(acc[label]):.3f} | {np.mean(fp[label]):.1f} | {np.mean(fn[label]):.1f} | "
                    f"{np.mean(seconds):.1f} |"
                )
                print(rows[-1], file=sys.stderr, flush=True)
    head = [
        f"Structure accuracy (mean +- std over seeds), temporal rule, target `{cfg.target}`; "
        "FP/FN = mean wrong / missed edges; s = seconds per sweep.",
        "",
        "| system | n | kernel_width | threshold | seeds | accuracy | FP | FN | s/sweep |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    return "\n".join(head + rows)


def parse_args(argv: list[str] | None = None) -> StructureAccuracyConfig:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small run (< 2 min): chain only, n=300, 2 seeds")
    p.add_argument("--systems", nargs="+", choices=["vehicle", "chain", "car"])
    p.add_argument("--n", type=int)
    p.add_argument("--seeds", type=int)
    p.add_argument("--widths", nargs="+")
    p.add_argument("--target", choices=["next", "delta"])
    p.add_argument("--n-jobs", type=int)
    a = p.parse_args(argv)
    cfg = StructureAccuracyConfig()
    if a.quick:
        cfg.systems, cfg.n, cfg.seeds = ["chain"], 300, 2
    for name in ("systems", "n", "seeds", "widths", "target", "n_jobs"):
        if getattr(a, name) is not None:
            setattr(cfg, name, getattr(a, name))
    if cfg.n < 20 or cfg.seeds < 1:
        p.error("--n must be >= 20 and --seeds >= 1")
    return cfg


if __name__ == "__main__":
    print(run(parse_args()))
