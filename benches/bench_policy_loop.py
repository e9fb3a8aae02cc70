"""The policy loop of one `cpu`-preset run, this tree against a baseline commit, in one run.

A reduced but proportioned `focus_rs.train` run (FOCUS with the car's true mask, so the KCI
sweep, which this bench does not cover, is skipped): a world-model fit of `--wm-steps` optimiser
steps, then `--epochs` x `--steps` SAC updates with a rollout round every `--rollout-freq` steps
and an evaluation per epoch. The `cpu` preset's full run has 11,600 model steps against 30,000
SAC updates (0.39); the defaults keep that ratio.

Each repeat runs the baseline and this tree as two subprocesses, alternating which goes first,
each with PYTHONPATH set to its own tree (the baseline is `git archive`d from `--baseline` into a
temporary folder and given this tree's compiled core; this tree is copied there too, so edits made
during the bench do not leak in), so both see the same machine load. It
prints each stage's median wall seconds, the whole run's CPU seconds (user + system: on a shared
machine they move less with the other load than wall time), the ratio new / old, the load
average, and whether the metrics of the two versions are identical (they must be, to the bit).

Usage (from the repository root, with the dataset made first):
    python -c "from focus_rs.data import make_dataset, save_dataset; \
        save_dataset(make_dataset('car', 'random', size=20000, seed=0), '/tmp/car-random-20k.npz')"
    OMP_NUM_THREADS=1 python benches/bench_policy_loop.py --dataset /tmp/car-random-20k.npz \
        --baseline 1df2817 --repeats 3
    python benches/bench_policy_loop.py --dataset ... --profile 25   # top cProfile rows, old then new
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The child: one timed run, stage times gathered by wrapping the public entry points (both trees
# have them), metrics as exact float reprs so the comparison is bitwise.
CHILD = r"""
import json, sys, time, cProfile, pstats, io
args = json.loads(sys.argv[1])
import numpy as np
import focus_rs
from focus_rs.algos import mopo as mopo_module
from focus_rs.envs import true_mask
from focus_rs.policies import evaluation
from focus_rs.policies import sac as sac_module
from focus_rs.world_models import ensemble

times = {"world_model_fit": 0.0, "rollouts": 0.0, "sac_updates": 0.0, "evaluation": 0.0}

def timed(owner, name, key):
    original = getattr(owner, name)
    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return original(*a, **k)
        finally:
            times[key] += time.perf_counter() - t
    setattr(owner, name, wrapper)

timed(ensemble.EnsembleDynamics, "fit", "world_model_fit")
timed(mopo_module.MOPOTrainer, "rollout", "rollouts")
timed(sac_module.SACAgent, "update", "sac_updates")
timed(evaluation, "evaluate_policy", "evaluation")
mask = true_mask("focus_rs/CarDriving-v0").astype(int).tolist()

def run():
    return focus_rs.train(
        algo="focus", dataset=args["dataset"], seed=args["seed"], out=None, progress=False,
        structure={"mask": mask}, world_model={"max_gradient_steps": args["wm_steps"]},
        mopo={"epochs": args["epochs"], "steps_per_epoch": args["steps"], "rollout_freq": args["rollout_freq"]},
    )

import resource

def cpu_seconds():
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime

profiler = cProfile.Profile() if args["profile"] else None
start, cpu_start = time.perf_counter(), cpu_seconds()
if profiler is not None:
    profiler.enable()
result = run()
if profiler is not None:
    profiler.disable()
times["total"] = time.perf_counter() - start
# On a shared machine the process's own CPU seconds move less with other load than wall seconds.
times["total_cpu"] = cpu_seconds() - cpu_start
report = {"times": times, "metrics": [{k: repr(v) for k, v in row.items() if k != "wall_s"} for row in result.metrics]}
if profiler is not None:
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(args["profile"])
    report["profile"] = text.getvalue()
print("BENCH_JSON " + json.dumps(report))
"""


def baseline_tree(commit: str, dest: Path) -> Path:
    """The baseline's python/ folder, extracted with git archive, with this tree's compiled core."""
    dest.mkdir(parents=True)
    archive = dest / "baseline.tar"
    command = ["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive), commit, "python"]
    subprocess.run(command, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(dest, filter="data")
    cores = sorted((ROOT / "python" / "focus_rs").glob("_core*.so"))
    if not cores:
        sys.exit("no compiled focus_rs/_core*.so in this tree's python/focus_rs (copy the base install's)")
    for core in cores:
        shutil.copy2(core, dest / "python" / "focus_rs" / core.name)
    return dest / "python"


def run_child(pythonpath: Path, args: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env.setdefault(var, "1")
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(args)], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"child run under {pythonpath} failed:\n{proc.stderr[-4000:]}")
    line = next(line for line in proc.stdout.splitlines() if line.startswith("BENCH_JSON "))
    return json.loads(line[len("BENCH_JSON "):])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", required=True, help="dataset id or path (a car dataset)")
    parser.add_argument("--baseline", default="main", help="commit to compare against (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--wm-steps", type=int, default=390, help="world-model optimiser steps")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=500, help="SAC updates per epoch")
    parser.add_argument("--rollout-freq", type=int, default=500)
    parser.add_argument(
        "--profile", type=int, default=0,
        help="instead of timing: print this many cProfile rows (by own time) of one run of each tree",
    )
    opts = parser.parse_args()
    args = {
        "dataset": opts.dataset, "seed": opts.seed, "wm_steps": opts.wm_steps, "epochs": opts.epochs,
        "steps": opts.steps, "rollout_freq": opts.rollout_freq, "profile": opts.profile,
    }
    with tempfile.TemporaryDirectory(prefix="bench_policy_loop_") as tmp:
        old_path = baseline_tree(opts.baseline, Path(tmp) / "old")
        if opts.profile:
            for name, path in (("baseline " + opts.baseline, old_path), ("this tree", ROOT / "python")):
                report = run_child(path, args)
                print(f"==== {name}: stage seconds {json.dumps(report['times'])}")
                print(report["profile"])
            return
        # A snapshot of this tree, so that edits made while the bench runs do not leak into it.
        new_path = Path(tmp) / "new" / "python"
        shutil.copytree(ROOT / "python", new_path, ignore=shutil.ignore_patterns("__pycache__"))
        with open("/proc/loadavg") as handle:
            load_before = handle.read().split()[:3]
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        for repeat in range(opts.repeats):
            order = [("old", old_path), ("new", new_path)]
            for name, path in order if repeat % 2 == 0 else order[::-1]:
                runs[name].append(run_child(path, args))
                stages = " ".join(f"{k} {v:.1f}" for k, v in runs[name][-1]["times"].items())
                print(f"repeat {repeat} {name}: {stages} s", flush=True)
        with open("/proc/loadavg") as handle:
            load_after = handle.read().split()[:3]
    print(f"\nbaseline {opts.baseline} vs this tree; {opts.repeats} repeats; seed {opts.seed}; "
          f"load average before {' '.join(load_before)}, after {' '.join(load_after)}")
    print(f"{'stage':<16} {'old median s':>12} {'new median s':>12} {'new / old':>9}")
    for stage in ("world_model_fit", "sac_updates", "rollouts", "evaluation", "total", "total_cpu"):
        old = statistics.median(r["times"][stage] for r in runs["old"])
        new = statistics.median(r["times"][stage] for r in runs["new"])
        print(f"{stage:<16} {old:>12.2f} {new:>12.2f} {new / old if old else float('nan'):>9.3f}")
    # Columns one version writes and the other does not (e.g. a new criterion) are listed, and the
    # comparison runs over the columns both write.
    old_keys, new_keys = set(runs["old"][0]["metrics"][0]), set(runs["new"][0]["metrics"][0])
    if old_keys != new_keys:
        print(f"columns only old: {sorted(old_keys - new_keys)}; only new: {sorted(new_keys - old_keys)}")
    common = old_keys & new_keys

    def shared(run: dict) -> list[dict]:
        return [{k: v for k, v in row.items() if k in common} for row in run["metrics"]]

    reference = shared(runs["old"][0])
    identical = all(shared(r) == reference for r in runs["old"] + runs["new"])
    print(f"metrics ({len(common)} shared columns, every epoch) of every run identical to the bit: {identical}")
    if not identical:
        for key, value in reference[-1].items():
            other = shared(runs["new"][0])[-1].get(key)
            if other != value:
                print(f"  {key}: old {value}, new {other}")


if __name__ == "__main__":
    main()
