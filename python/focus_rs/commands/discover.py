"""`focus-rs discover DATA`: learn the causal mask of a transition dataset and print it.

DATA is anything `focus_rs.data.load_dataset` takes (a Minari id, a D4RL-style .hdf5 or .npz file,
a Minari folder), or a bare .npz with `observations` (n, n_s), `actions` (n, n_a; may be absent
or have 0 columns for autonomous systems) and `next_observations` (n, n_s), e.g. as written by
`numpy.savez`. A bare .npz is read with numpy alone, so structure learning on one needs neither
h5py nor minari.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from focus_rs._core import InvalidInputError


@dataclass
class DiscoverConfig:
    """Options of `focus-rs discover` (they mirror `focus_rs.discover_structure`).

    Attributes:
        data: a dataset id or file (see the module docstring).
        test: "kci" or "fisherz".
        rule: conditioning rule, "temporal", "all" or "none".
        threshold: "auto", "gap", "fdr", "alpha", a level such as "0.01", or "fdr:Q" / "alpha:A".
        target: "next" (s_{t+1}) or "delta" (s_{t+1} - s_t).
        kernel_width: "auto", "empirical", "median", "gp" or a positive number.
        max_samples: rows per sweep; more rows are split into `repeats` seeded subsamples.
        repeats: subsample sweeps when the data has more than `max_samples` rows.
        seed: seed of the subsamples and random draws.
        n_jobs: worker threads; None means all cores.
        names: n_s + n_a variable names (states then actions), or None for s0.., a0...
        out: where to write the structure as JSON (None: not written).
        plot: where to write the heat map figure (None: not drawn).
        progress: draw a progress bar on stderr.
        subtract_own_state: for i != j test s'_j - s_j instead of s'_j (see discover_structure).
        large_n: above max_samples rows, "auto" / "subsample" (the seeded subsample vote) or
            "block" (every row, in blocks; see discover_structure).
        block_size: rows per block of the block route (None: its default).
        backend: "local" or "ray" (the block route's units as Ray tasks).
        address: the Ray cluster to connect to with backend "ray" (None: a local Ray instance).
    """

    data: str
    test: str = "kci"
    rule: str = "temporal"
    threshold: Any = "auto"
    target: str = "next"
    kernel_width: str | float = "auto"
    max_samples: int = 2000
    repeats: int = 1
    seed: int = 0
    n_jobs: int | None = None
    names: list[str] | None = field(default=None)
    out: str | None = None
    plot: str | None = None
    progress: bool = True
    subtract_own_state: bool = False
    large_n: str = "auto"
    block_size: int | None = None
    backend: str = "local"
    address: str | None = None


def parse_threshold(text: str) -> Any:
    """Command-line threshold text -> the `threshold` argument of `discover_structure`."""
    if ":" in text:
        rule, _, level = text.partition(":")
        try:
            return (rule, float(level))
        except ValueError:
            raise argparse.ArgumentTypeError(f"threshold level must be a number, got {level!r}") from None
    try:
        return float(text)
    except ValueError:
        return text


def parse_kernel_width(text: str) -> str | float:
    """Command-line kernel width text -> a rule name or a number."""
    try:
        return float(text)
    except ValueError:
        return text


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the `discover` sub-command."""
    defaults = DiscoverConfig(data="")
    parser = subparsers.add_parser(
        "discover",
        help="learn the causal mask of a transition dataset (id, .hdf5, .npz)",
        description="Run the FOCUS structure sweep (one CI test per input at t and state at t+1) on "
        "DATA (a Minari id, a D4RL-style .hdf5 or .npz, or an .npz with arrays observations, actions, "
        "next_observations) and print the p-value matrix (* marks an edge).",
    )
    parser.add_argument("data", help="dataset id or file")
    parser.add_argument(
        "--test", default=defaults.test, choices=["kci", "fisherz"], help="CI test (default: %(default)s)"
    )
    parser.add_argument(
        "--rule",
        default=defaults.rule,
        choices=["temporal", "all", "none"],
        help="conditioning rule (default: %(default)s)",
    )
    parser.add_argument(
        "--threshold",
        default=defaults.threshold,
        type=parse_threshold,
        help="auto, gap, fdr, alpha, a level (0.01) or fdr:Q / alpha:A (default: %(default)s)",
    )
    parser.add_argument(
        "--target", default=defaults.target, choices=["next", "delta"], help="t+1 quantity (default: %(default)s)"
    )
    parser.add_argument(
        "--kernel-width",
        default=defaults.kernel_width,
        type=parse_kernel_width,
        help="auto, empirical, median, gp or a positive number (default: %(default)s)",
    )
    parser.add_argument(
        "--max-samples", type=int, default=defaults.max_samples, help="rows per sweep (default: %(default)s)"
    )
    parser.add_argument("--repeats", type=int, default=defaults.repeats, help="subsample sweeps (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed (default: %(default)s)")
    parser.add_argument("--n-jobs", type=int, default=defaults.n_jobs, help="worker threads (default: all cores)")
    parser.add_argument("--names", default=None, help="comma-separated names, states then actions")
    parser.add_argument("--out", default=None, help="write the structure as JSON here")
    parser.add_argument("--plot", default=None, help="write the heat map (png, pdf, ...) here")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--subtract-own-state", action="store_true", help="test s'_j - s_j for inputs other than s_j")
    parser.add_argument(
        "--large-n",
        default=defaults.large_n,
        choices=["auto", "subsample", "block"],
        help="route above --max-samples rows (default: %(default)s)",
    )
    parser.add_argument("--block-size", type=int, default=None, help="rows per block of the block route")
    parser.add_argument(
        "--backend", default=defaults.backend, choices=["local", "ray"], help="where the block route runs"
    )
    parser.add_argument("--address", default=None, help="Ray cluster address for --backend ray")
    parser.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> DiscoverConfig:
    """The `DiscoverConfig` of parsed command-line arguments."""
    names = None if args.names is None else [name.strip() for name in args.names.split(",")]
    return DiscoverConfig(
        data=args.data,
        test=args.test,
        rule=args.rule,
        threshold=args.threshold,
        target=args.target,
        kernel_width=args.kernel_width,
        max_samples=args.max_samples,
        repeats=args.repeats,
        seed=args.seed,
        n_jobs=args.n_jobs,
        names=names,
        out=args.out,
        plot=args.plot,
        progress=not args.no_progress,
        subtract_own_state=args.subtract_own_state,
        large_n=args.large_n,
        block_size=args.block_size,
        backend=args.backend,
        address=args.address,
    )


def load_transitions(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """observations, actions (possibly 0 columns) and next_observations of a dataset id or file."""
    if not (path.endswith(".npz") and os.path.isfile(path)):
        return _load_with_the_data_layer(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{path}: cannot read as .npz ({exc})") from exc
    with archive:
        if not hasattr(archive, "files"):
            raise InvalidInputError(f"{path}: expected an .npz archive, got a single array")
        missing = [key for key in ("observations", "next_observations") if key not in archive.files]
        if missing:
            raise InvalidInputError(
                f"{path}: missing array(s) {', '.join(missing)} (found: {', '.join(archive.files) or 'none'})"
            )
        observations = archive["observations"]
        next_observations = archive["next_observations"]
        if "actions" in archive.files:
            actions = archive["actions"]
        else:
            actions = np.zeros((len(observations), 0))
    return observations, actions, next_observations


def _load_with_the_data_layer(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from focus_rs.data import load_dataset

    dataset = load_dataset(path)
    return dataset.observations, dataset.actions, dataset.next_observations


def variable_names(path: str, width: int) -> list[str] | None:
    """The env's state and action names when DATA is a dataset of a shipped env, else None."""
    if path.endswith(".npz") and os.path.isfile(path):
        return None
    from focus_rs.data import load_dataset
    from focus_rs.graph import env_variable_names

    env_id = (load_dataset(path).metadata or {}).get("env_id")
    return None if env_id is None else env_variable_names(env_id, n_inputs=width)


def discover(config: DiscoverConfig) -> Any:
    """Run the sweep of `config`; writes `out`/`plot` when set and returns the `CausalStructure`."""
    from focus_rs.structure import discover_structure

    observations, actions, next_observations = load_transitions(config.data)
    if config.backend == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(address=config.address)
    names = config.names
    if names is None:
        names = variable_names(config.data, observations.shape[1] + actions.shape[1])
    structure = discover_structure(
        observations,
        actions,
        next_observations,
        test=config.test,
        rule=config.rule,
        threshold=config.threshold,
        target=config.target,
        kernel_width=config.kernel_width,
        max_samples=config.max_samples,
        repeats=config.repeats,
        seed=config.seed,
        n_jobs=config.n_jobs,
        names=names,
        progress=config.progress,
        subtract_own_state=config.subtract_own_state,
        large_n=config.large_n,
        block_size=config.block_size,
        backend=config.backend,
    )
    if config.out is not None:
        structure.save(config.out)
    if config.plot is not None:
        structure.plot(config.plot)
    return structure


def run(args: argparse.Namespace) -> int:
    """Entry point of `focus-rs discover`: prints the matrix; errors go to stderr with exit code 2."""
    from focus_rs.errors import FocusError

    config = config_from_args(args)
    try:
        structure = discover(config)
    except (FocusError, TypeError, ValueError, OSError, ImportError) as exc:
        print(f"focus-rs discover: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{structure.n_samples} transitions, {structure.sweeps} sweep(s) of {structure.samples_per_sweep} rows; "
        f"test {structure.options['test']}, rule {structure.options['rule']}, "
        f"kernel width {structure.options['kernel_width']}"
    )
    print(structure.format_matrix())
    if structure.sweeps > 1:
        print("\nedge frequency over sweeps:")
        print(structure.format_matrix(values="edge_frequency"))
    if config.out is not None:
        print(f"structure written to {config.out}")
    if config.plot is not None:
        print(f"figure written to {config.plot}")
    return 0
