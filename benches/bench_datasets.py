"""Dataset build and storage times: random datasets of the car and InvertedPendulum, and writing /
reading them as Minari, .npz and .hdf5.

Usage: OMP_NUM_THREADS=1 python benches/bench_datasets.py [--size 20000] [--repeats 3]
Prints medians. Minari datasets go to a temporary MINARI_DATASETS_PATH (removed afterwards).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(tmp) / "minari")
        from focus_rs.data import load_dataset, make_dataset, save_dataset

        print(f"size {args.size} transitions, median of {args.repeats}")
        for env in ("car", "pendulum"):
            build = [timed(lambda: make_dataset(env, "random", size=args.size, seed=0)) for _ in range(args.repeats)]
            ds = make_dataset(env, "random", size=args.size, seed=0)
            line = f"{env:9s} build random {statistics.median(build):6.2f} s ({args.size / statistics.median(build):8.0f} steps/s)"
            for fmt in ("minari", "npz", "hdf5"):
                saves, loads = [], []
                for r in range(args.repeats):
                    target = f"focus_rs/{env}-bench{r}-v0" if fmt == "minari" else str(Path(tmp) / f"{env}{r}.{fmt}")
                    saves.append(timed(lambda: save_dataset(ds, target)))
                    loads.append(timed(lambda: load_dataset(target)))
                line += f" | {fmt} save {statistics.median(saves):5.2f} s load {statistics.median(loads):5.2f} s"
            print(line)


if __name__ == "__main__":
    main()
