"""Time, peak memory and accuracy of the large-n routes against the subsample default.

    python benches/bench_large_n.py [--dataset focus_rs/car-random-v0] [--rows 100000] [--n-jobs 2]
                                    [--routes residual block subsample] [--backend local] [--episodes]
    python benches/bench_large_n.py --routes residual residual:statistic=hotelling,z_weights=0,x_cosines=0

A route `residual:KEY=VALUE,...` runs the residual route with those settings in place of the defaults
(keys: statistic, z_weights, x_cosines, extra_features; the last line above is the route before the
standardised sum, the z weights and the x cosine).

With --gym-env ENV (e.g. Walker2d-v5, a 23 x 17 sweep) the rows are ENV's transitions under seeded
uniform random actions (no true mask: accuracy "-"); a --rows beyond the stored dataset generates
car random in memory (seed 0), e.g. --rows 1000000.

Runs the 7 x 6 car sweep of `discover_structure` on the dataset's first --rows transitions once
per route, each in its own process (so peak RSS is that route's), and prints seconds, the ratio
to the subsample default (max_samples = 2000, repeats = 1: what the project ran before the
block route), peak RSS, accuracy against the exact car mask, the block layout and the smallest
effective sample size. The dataset is loaded when stored locally, else generated in memory
with `make_dataset(env="car", kind="random", size=rows, seed=0)`. Load average is printed:
other processes share the CPU, so compare ratios from one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def load_average() -> list[str]:
    """The 1, 5 and 15 minute load averages (other processes share the CPU)."""
    with open("/proc/loadavg") as handle:
        return handle.read().split()[:3]


def load_transitions(dataset: str, rows: int, gym_env: str | None = None):
    """(states, actions, next states, env id, episode starts) of the first `rows` transitions: the
    stored dataset, car random generated in memory when it is missing or too short, or with
    `gym_env` that env under seeded uniform random actions (the package's random-data builder)."""
    import numpy as np

    from focus_rs.data import load_dataset, make_dataset
    from focus_rs.data.builders import build_random

    if gym_env:
        ds = build_random(gym_env, rows, seed=0)
    else:
        try:
            ds = load_dataset(dataset)
            if len(ds.observations) < rows:
                held = len(ds.observations)
                print(f"# {dataset} holds {held} rows; generating {rows} of car random, seed 0", file=sys.stderr)
                ds = make_dataset("car", "random", size=rows, seed=0)
        except Exception as exc:  # noqa: BLE001 - fall back to generating the same data in memory
            print(f"# {dataset} not loadable ({type(exc).__name__}); generating car random, seed 0", file=sys.stderr)
            ds = make_dataset("car", "random", size=rows, seed=0)
    ends = np.asarray(ds.terminals[:rows], bool) | np.asarray(ds.timeouts[:rows], bool)
    starts = np.concatenate([[0], np.flatnonzero(ends[:-1]) + 1])
    env_id = None if gym_env else ds.metadata.get("env_id")
    return ds.observations[:rows], ds.actions[:rows], ds.next_observations[:rows], env_id, starts


# Residual-route settings a route spec may set, and the focus_rs.large_n default each replaces.
RESIDUAL_SETTINGS = {
    "statistic": ("RESIDUAL_STATISTIC", str),
    "z_weights": ("RESIDUAL_Z_WEIGHTS", lambda v: v not in ("0", "false", "False")),
    "x_cosines": ("RESIDUAL_X_COSINES", int),
    "extra_features": ("RESIDUAL_EXTRA_FEATURES", int),
}


def apply_route_settings(spec: str) -> str:
    """Sets the residual-route defaults named in `spec` ("residual:key=value,...") in this
    process and returns the route name."""
    from focus_rs import large_n

    route, _, settings = spec.partition(":")
    for item in filter(None, settings.split(",")):
        key, _, value = item.partition("=")
        if route != "residual" or key not in RESIDUAL_SETTINGS:
            raise SystemExit(
                f"unknown route setting {item!r} in {spec!r} (residual keys: {', '.join(RESIDUAL_SETTINGS)})"
            )
        name, parse = RESIDUAL_SETTINGS[key]
        setattr(large_n, name, parse(value))
    return route


def run_one(args: argparse.Namespace, spec: str) -> dict:
    import numpy as np

    import focus_rs
    from focus_rs.envs import true_mask

    route = apply_route_settings(spec)

    s, a, nxt, env_id, starts = load_transitions(args.dataset, args.rows, args.gym_env)
    start = time.perf_counter()
    st = focus_rs.discover_structure(
        s,
        a,
        nxt,
        large_n=route,
        n_jobs=args.n_jobs,
        seed=0,
        backend=args.backend,
        episode_starts=starts if args.episodes else None,
    )
    secs = time.perf_counter() - start
    truth = None if args.gym_env else true_mask(env_id or "focus_rs/CarDriving-v0", kind="exact")
    return {
        "route": spec,
        "rows": int(s.shape[0]),
        "seconds": secs,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "accuracy": None if truth is None else float(np.mean(st.mask == truth)),
        "shape": list(st.mask.shape),
        "edges": int(st.mask.sum()),
        "blocks": st.options.get("blocks", st.options.get("batches")),
        "block_size": st.options.get("block_size"),
        "effective_samples": getattr(st, "effective_samples", None),
        "samples_per_sweep": st.samples_per_sweep,
        "episodes": len(starts),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="focus_rs/car-random-v0")
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--n-jobs", type=int, default=2)
    parser.add_argument("--routes", nargs="+", default=["residual", "block", "subsample"])
    parser.add_argument("--backend", default="local")
    parser.add_argument("--episodes", action="store_true", help="pass the dataset's episode starts")
    parser.add_argument(
        "--gym-env",
        default=None,
        help="a gymnasium env (e.g. Walker2d-v5: 17 states, 6 actions) stepped with random actions, not --dataset",
    )
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_one(args, args.child)))
        return
    print(f"load average before: {load_average()}")
    results = []
    for route in args.routes:
        cmd = [
            sys.executable,
            __file__,
            "--child",
            route,
            "--dataset",
            args.dataset,
            "--rows",
            str(args.rows),
            "--n-jobs",
            str(args.n_jobs),
            "--backend",
            args.backend,
        ]
        cmd += (["--episodes"] if args.episodes else []) + (["--gym-env", args.gym_env] if args.gym_env else [])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        results.append(json.loads(out))
    base = next((r["seconds"] for r in results if r["route"] == "subsample"), None)
    print(
        "| route | sweep | rows used | s | ratio to subsample | peak RSS MiB | accuracy | edges "
        "| blocks/batches x rows "
        "| min ESS |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        ratio = f"{r['seconds'] / base:.2f}" if base else "-"
        size = r["block_size"] if r["block_size"] else r["rows"] // r["blocks"] if r["blocks"] else 0
        layout = f"{r['blocks']} x {size}" if r["blocks"] else "-"
        ess = f"{r['effective_samples']:.0f}" if r["effective_samples"] is not None else "-"
        accuracy = "-" if r["accuracy"] is None else f"{r['accuracy']:.3f}"
        sweep = f"{r['shape'][0]} x {r['shape'][1]}"
        print(
            f"| {r['route']} | {sweep} | {r['samples_per_sweep']} | {r['seconds']:.1f} | {ratio} | "
            f"{r['peak_rss_mib']:.0f} | {accuracy} | {r['edges']} | {layout} | {ess} |"
        )
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
