"""Measure MOPO's rollout horizon H and penalty lambda on a dataset: a grid of `focus-rs train` runs.

    # the grid: every (algo, seed) fits its world model once, in the first cell; the other cells
    # reuse it (`--world-model-from`), so they differ from it only by H and lambda
    python scripts/research/rollout_settings.py run --dataset focus_rs/car-random-v0 --seeds 0 1 2 \\
        --cells 5:1 1:1 5:0.5 5:2.5 --out runs/rollout-settings/car-random --jobs 2

    # the table: any run directories (searched recursively), grouped by dataset, algo, H, lambda
    python scripts/research/rollout_settings.py table runs/rollout-settings/car-random --last 5

`table` reports, per cell, the final evaluation (10 episodes, the issue's figure) and the mean of
the last `--last` evaluations (less noisy, so it is what the choice uses), each as mean +- sample
std over seeds, and then per dataset the cell with the highest mean normalised last-k return
averaged over the algorithms present (one default for FOCUS and MOPO alike, so neither is tuned
while the other is not). Choosing on evaluation returns in the real environment is how MOPO's
settings were chosen; it is optimistic for offline RL, where such returns are not available.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tomllib
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from focus_rs.algos import config_from_dict


def _cell(text: str) -> tuple[int, float]:
    try:
        horizon, penalty = text.split(":")
        return int(horizon), float(penalty)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"a cell is H:lambda such as 5:1, got {text!r}") from exc


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _to_toml(settings: dict) -> str:
    """The nested settings as TOML: top-level values, then one table per nested dict."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in settings.items() if not isinstance(v, dict)]
    for table, values in settings.items():
        if isinstance(values, dict):
            lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def _run_name(algo: str, horizon: int, penalty: float, seed: int) -> str:
    return f"{algo}-H{horizon}-lam{penalty:g}-s{seed}"


def _train(command: list[str], log: Path) -> int:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    with log.open("w") as handle:
        return subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env).returncode


def run_grid(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base_settings: dict = {}
    if args.config is not None:
        with open(args.config, "rb") as handle:
            base_settings = tomllib.load(handle)
    base_cell, other_cells = args.cells[0], args.cells[1:]
    # One TOML per cell, written before any run starts: the shared overrides plus its H and lambda.
    cell_tomls: dict[tuple[int, float], Path] = {}
    for horizon, penalty in args.cells:
        settings = json.loads(json.dumps(base_settings))
        settings.setdefault("mopo", {}).update(rollout_horizon=horizon, penalty_coef=float(penalty))
        cell_tomls[(horizon, penalty)] = out / f"H{horizon}-lam{penalty:g}.toml"
        cell_tomls[(horizon, penalty)].write_text(_to_toml(settings))

    def command(algo: str, cell: tuple[int, float], seed: int, base: Path | None) -> tuple[list[str], Path]:
        run_dir = out / _run_name(algo, *cell, seed)
        cmd = [sys.executable, "-m", "focus_rs.cli", "train", "--algo", algo, "--dataset", args.dataset, "--seed", str(seed),
               "--preset", args.preset, "--config", str(cell_tomls[cell]), "--out", str(run_dir), "--no-progress"]
        if (run_dir / "checkpoints" / "last.pt").exists():
            cmd.append("--resume")  # an interrupted grid continues where it stopped
        if base is not None:
            cmd += ["--world-model-from", str(base)]
        return cmd, run_dir

    def launch(job: tuple[list[str], Path]) -> tuple[Path, int]:
        cmd, run_dir = job
        if (run_dir / "result.json").is_file():
            return run_dir, 0
        code = _train(cmd, run_dir.parent / f"{run_dir.name}.log")  # not with_suffix: "lam0.5" holds a dot
        print(f"{'done' if code == 0 else f'FAILED ({code})'}: {run_dir}", flush=True)
        return run_dir, code

    pairs = [(algo, seed) for seed in args.seeds for algo in args.algos]
    failures = 0
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        bases = dict(zip(pairs, pool.map(launch, [command(a, base_cell, s, None) for a, s in pairs])))
        failures += sum(code != 0 for _, code in bases.values())
        jobs = [command(a, cell, s, bases[(a, s)][0]) for cell in other_cells for a, s in pairs if bases[(a, s)][1] == 0]
        failures += sum(code != 0 for _, code in pool.map(launch, jobs))
    print(f"{len(pairs) * len(args.cells)} runs planned, {failures} failed; table: python {sys.argv[0]} table {out}")
    return 1 if failures else 0


def _load_run(run_dir: Path, last: int) -> dict | None:
    resolved_path, result_path = run_dir / "resolved.json", run_dir / "result.json"
    if not (resolved_path.is_file() and result_path.is_file()):
        return None
    config = json.loads(resolved_path.read_text())["config"]
    result = json.loads(result_path.read_text())
    # Everything but the seed, the cell and bookkeeping must agree for runs to share a row; fields
    # added since a run was made take their defaults, as they did then.
    rest = json.loads(json.dumps(config_from_dict(config).to_dict()))
    for key in ("seed", "out", "progress", "world_model_from"):
        rest.pop(key, None)
    rest["mopo"].pop("rollout_horizon"), rest["mopo"].pop("penalty_coef")
    if config["algo"] == "mopo" and rest["structure"].get("mask") is None:
        rest.pop("structure")  # MOPO's all-ones mask ignores the discovery settings
    fingerprint = hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()[:6]
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    tail = rows[-last:]
    return {
        "dir": str(run_dir), "config": fingerprint,
        "dataset": config["dataset"], "algo": config["algo"], "seed": config["seed"],
        "H": int(config["mopo"]["rollout_horizon"]), "lambda": float(config["mopo"]["penalty_coef"]),
        "final": float(result["final_return_mean"]), "final_norm": float(result["final_normalized_mean"]),
        "tail": statistics.fmean(float(r["eval_return_mean"]) for r in tail),
        "tail_norm": statistics.fmean(float(r["eval_normalized_mean"]) for r in tail),
    }


def _spread(values: list[float]) -> str:
    mean = statistics.fmean(values)
    if len(values) < 2:
        return f"{mean:.1f}"  # one seed: no spread to give
    return f"{mean:.1f} +- {statistics.stdev(values):.1f}"


def table(args: argparse.Namespace) -> int:
    runs = []
    for root in args.run_dirs:
        for result in sorted(Path(root).rglob("result.json")):
            run = _load_run(result.parent, args.last)
            if run is not None:
                runs.append(run)
    if not runs:
        print("no finished runs (result.json + resolved.json) under", " ".join(args.run_dirs))
        return 1
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for run in runs:
        key = (run["dataset"], run["algo"], run["H"], run["lambda"], run["config"])
        twin = next((r for r in groups[key] if r["seed"] == run["seed"]), None)
        if twin is not None:
            same = (twin["final"], twin["tail"]) == (run["final"], run["tail"])
            print(f"note: {run['dir']} repeats {twin['dir']} (seed {run['seed']}, {'identical' if same else 'DIFFERENT'} returns); counted once")
            continue
        groups[key].append(run)
    if any(len({key[4] for key in groups if key[:2] == pair}) > 1 for pair in {key[:2] for key in groups}):
        print("note: the runs hold several configs besides H and lambda (column 'config'); only rows of one config are compared")
    print(f"| dataset | algo | H | lambda | config | seeds | final return | normalised | last-{args.last} return | last-{args.last} normalised |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for (dataset, algo, horizon, penalty, fingerprint), members in sorted(groups.items()):
        members.sort(key=lambda r: r["seed"])
        seeds = ",".join(str(r["seed"]) for r in members)
        print(f"| {dataset} | {algo} | {horizon} | {penalty:g} | {fingerprint} | {seeds} | {_spread([r['final'] for r in members])} | "
              f"{_spread([r['final_norm'] for r in members])} | {_spread([r['tail'] for r in members])} | "
              f"{_spread([r['tail_norm'] for r in members])} |")
    print()
    for dataset in sorted({key[0] for key in groups}):
        algos = sorted({key[1] for key in groups if key[0] == dataset})
        # Per algo, the config with the most runs on this dataset is the one compared across cells.
        chosen = {algo: statistics.mode([key[4] for key in groups if key[:2] == (dataset, algo) for _ in groups[key]]) for algo in algos}
        cells = sorted({key[2:4] for key in groups if key[0] == dataset})
        scores = {}
        for cell in cells:
            per_algo = [groups.get((dataset, algo, *cell, chosen[algo])) for algo in algos]
            if any(not members or len(members) < args.min_seeds for members in per_algo):
                continue  # a cell counts only where every algorithm has enough seeds
            scores[cell] = statistics.fmean(statistics.fmean(r["tail_norm"] for r in members) for members in per_algo)
        if not scores:
            print(f"{dataset}: no cell with >= {args.min_seeds} seeds for every algorithm ({', '.join(algos)})")
            continue
        ranked = sorted(scores.items(), key=lambda item: -item[1])
        listing = ", ".join(f"H={h} lambda={p:g}: {s:.1f}" for (h, p), s in ranked)
        print(f"{dataset}: mean normalised last-{args.last} return over {', '.join(algos)} -> {listing}; best H={ranked[0][0][0]} lambda={ranked[0][0][1]:g}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    grid = sub.add_parser("run", help="run the grid")
    grid.add_argument("--dataset", required=True)
    grid.add_argument("--algos", nargs="+", default=["focus", "mopo"], choices=["focus", "mopo"])
    grid.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    grid.add_argument("--cells", nargs="+", type=_cell, default=[(5, 1.0), (1, 1.0), (5, 0.5), (5, 2.5)],
                      help="H:lambda pairs; the first fits the world models the others reuse")
    grid.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    grid.add_argument("--config", default=None, help="TOML of further TrainConfig overrides, the same in every cell")
    grid.add_argument("--out", required=True)
    grid.add_argument("--jobs", type=int, default=2, help="runs side by side (each pinned to one torch thread)")
    grid.set_defaults(func=run_grid)
    summary = sub.add_parser("table", help="summarise finished runs")
    summary.add_argument("run_dirs", nargs="+")
    summary.add_argument("--last", type=int, default=5, help="evaluations averaged for the less noisy column")
    summary.add_argument("--min-seeds", type=int, default=3, help="seeds a cell needs (for every algo) to be chosen")
    summary.set_defaults(func=table)
    args = parser.parse_args(argv)
    if getattr(args, "jobs", 1) < 1 or getattr(args, "last", 1) < 1:
        parser.error("--jobs and --last must be >= 1")
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
