"""Calibration of the conditional KCI test: rejection rate under the null and power.

    python scripts/research/calibration.py [--quick] [--sizes 500 2000] [--dz 1 3 6] [--repeats 200]
                                  [--methods empirical gp auto] [--scenario nonlinear]
                                  [--dependences 0.5 0.1]

For every (n, |z|) cell: `repeats` seeded null problems (x and y nonlinear functions of a
correlated z, independent given z; see ``synthetic.ci_triple``) give the rejection rate at alpha,
and `power_repeats` problems where y also depends on x (y += d sin(2x), one column per d in
`dependences`) give the power. The goal of the default
test is a null rejection rate between 0.02 and 0.08 in every cell.

Methods: names accepted by ``focus_rs.kci_test(kernel_width=...)`` ("empirical" is the
reference, "gp" the GP-learned z-kernel, "auto" the default), "causal-learn" (KCI_CInd with its
defaults) and "causal-learn-gp" (use_gp=True), and "proto:VARIANT" for the NumPy prototype
variants of ``synthetic.prototype_kci``. Prints a markdown table; the standard error of a rate
r over R repeats is sqrt(r (1 - r) / R).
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


@dataclass
class CalibrationConfig:
    """Options of the calibration script."""

    #: Sample sizes n.
    sizes: list[int] = field(default_factory=lambda: [500, 2000])
    #: Conditioning-set sizes |z|.
    dz: list[int] = field(default_factory=lambda: [1, 3, 6])
    #: Null repeats per cell (the goal is stated for >= 200).
    repeats: int = 200
    #: Repeats under the alternative per cell.
    power_repeats: int = 100
    #: Strengths of the x -> y dependence under the alternative (y += dependence * sin(2x)), one
    #: power column each; the weak one is where the methods' power differs.
    dependences: list[float] = field(default_factory=lambda: [0.5, 0.1])
    #: Test level.
    alpha: float = 0.05
    #: Methods compared (see the module docstring).
    methods: list[str] = field(default_factory=lambda: ["empirical", "gp", "auto"])
    #: Data scenario of ``synthetic.ci_triple`` ("nonlinear" or "identity").
    scenario: str = "nonlinear"
    #: Base seed; problem r of cell (n, dz) uses Generator(PCG64([seed, n, dz, r, alt])).
    seed: int = 0


def pvalue(method: str, x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int) -> float:
    """p-value of one conditional test with the named method."""
    if method.startswith("proto:"):
        return synthetic.prototype_kci(x, y, z, method=method[len("proto:"):], seed=seed)
    if method in ("causal-learn", "causal-learn-gp"):
        from causallearn.utils.KCI.KCI import KCI_CInd

        return float(KCI_CInd(use_gp=method == "causal-learn-gp").compute_pvalue(x, y, z)[0])
    import focus_rs

    return float(focus_rs.kci_test(x, y, z, kernel_width=method, seed=seed).pvalue)


def rate(method: str, cfg: CalibrationConfig, n: int, dz: int, dependence: float) -> tuple[float, int, float]:
    """(rejection rate, repeats, seconds) of one cell; dependence 0 is the null.

    The problems of every dependence > 0 share their seeds: the power columns differ only in
    the strength of the x -> y term."""
    alternative = dependence > 0.0
    reps = cfg.power_repeats if alternative else cfg.repeats
    start = time.perf_counter()
    rejected = 0
    for r in range(reps):
        rng = np.random.default_rng([cfg.seed, n, dz, r, int(alternative)])
        x, y, z = synthetic.ci_triple(rng, n, dz, dependence=dependence, scenario=cfg.scenario)
        rejected += pvalue(method, x, y, z, seed=r) <= cfg.alpha
    return rejected / max(reps, 1), reps, time.perf_counter() - start


def run(cfg: CalibrationConfig) -> str:
    """Run every cell and return the markdown table."""
    power_cols = " | ".join(f"power ({d})" for d in cfg.dependences)
    lines = [
        f"Null rejection rate at alpha={cfg.alpha} (+- standard error; goal 0.02..0.08) and power at "
        f"dependence {', '.join(str(d) for d in cfg.dependences)} ({cfg.power_repeats} repeats each); "
        f"scenario `{cfg.scenario}`, seed {cfg.seed}.",
        "",
        f"| n | dz | method | null reps | null rate | {power_cols} | s/test |",
        "| --- | --- | --- | --- | --- | " + "--- | " * len(cfg.dependences) + "--- |",
    ]
    for n in cfg.sizes:
        for dz in cfg.dz:
            for method in cfg.methods:
                r0, k0, t0 = rate(method, cfg, n, dz, 0.0)
                powers = [rate(method, cfg, n, dz, d) for d in cfg.dependences] if cfg.power_repeats > 0 else []
                se = np.sqrt(r0 * (1 - r0) / max(k0, 1))
                ok = "" if 0.02 <= r0 <= 0.08 else " (!)"
                cols = " | ".join(f"{r1:.3f}" for r1, _, _ in powers) if powers else " | ".join("-" for _ in cfg.dependences)
                seconds = t0 + sum(t for _, _, t in powers)
                tests = k0 + sum(k for _, k, _ in powers)
                line = f"| {n} | {dz} | {method} | {k0} | {r0:.3f} +- {se:.3f}{ok} | {cols} | {seconds / max(tests, 1):.3f} |"
                lines.append(line)
                print(line, file=sys.stderr, flush=True)
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> CalibrationConfig:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small run (about 2 min): n=300, 30 null / 10 power repeats")
    p.add_argument("--sizes", type=int, nargs="+")
    p.add_argument("--dz", type=int, nargs="+")
    p.add_argument("--repeats", type=int)
    p.add_argument("--power-repeats", type=int)
    p.add_argument("--methods", nargs="+")
    p.add_argument("--scenario", choices=["nonlinear", "identity"])
    p.add_argument("--seed", type=int)
    p.add_argument("--dependences", type=float, nargs="+", help="x -> y strengths of the power columns")
    a = p.parse_args(argv)
    cfg = CalibrationConfig()
    if a.quick:
        cfg.sizes, cfg.repeats, cfg.power_repeats = [300], 30, 10
    for name in ("sizes", "dz", "repeats", "power_repeats", "methods", "scenario", "seed", "dependences"):
        if getattr(a, name) is not None:
            setattr(cfg, name, getattr(a, name))
    if cfg.repeats < 1 or cfg.power_repeats < 0:
        p.error("--repeats must be >= 1 and --power-repeats >= 0")
    if not cfg.dependences or any(not d > 0 for d in cfg.dependences):
        p.error("--dependences must be one or more values > 0")
    return cfg


if __name__ == "__main__":
    print(run(parse_args()))
