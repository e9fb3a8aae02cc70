"""The `focus-rs` command line: one sub-command per module in `focus_rs.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

import focus_rs

# Each module defines `add_parser(subparsers)` (which sets `func`) and is imported only
# when the command line is built, so `focus-rs discover` never imports torch.
COMMAND_MODULES: tuple[str, ...] = ("sac", "dataset", "train", "eval", "demo", "discover", "experiment")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="focus-rs",
        description="FOCUS: causal structure discovery and causal world models for offline RL.",
    )
    parser.add_argument("--version", action="version", version=f"focus-rs {focus_rs.__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"focus_rs.commands.{name}").add_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
