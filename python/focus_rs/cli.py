"""The `focus-rs` command line: one sub-command per module in `focus_rs.commands`.

Every command module defines ``COMMAND = GeneratedCommand(name, help, configs, execute)``.
``configs`` is the command's config dataclass, or a dict of one dataclass per sub-command
(``{"run": RunConfig, "report": ReportConfig}`` gives ``focus-rs NAME run ...`` and
``focus-rs NAME report ...``); tyro turns every field into a flag, nested dataclasses into
``--section.field`` flags, and the class docstrings into the help, so names, defaults and help are
written once, in the dataclass. ``execute(config)`` runs the parsed config and returns the exit
code. ``configs`` may also be a function returning them, so that listing the commands imports no
torch (`train`'s dataclasses import it). An optional ``defaults(argv)`` builds the default
instance from the raw arguments (``train`` layers its preset and ``--config`` file under the
flags this way).

Modules are imported only when the command line is built, so `focus-rs discover` never imports
torch. A user mistake (a bad value, a missing file, a run that exists) ends in one line on stderr
that says what to change (`report_user_error`, naming the command and its action:
``focus-rs dataset info: error: ...``), exit code 2; anything else is a bug and shows its
traceback. ``--debug`` (anywhere on the line) shows the traceback of user mistakes too, and debug
logging.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import importlib
import os
import sys
import traceback
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import focus_rs

COMMAND_MODULES: tuple[str, ...] = (
    "sac",
    "dataset",
    "train",
    "eval",
    "demo",
    "discover",
    "experiment",
    "completion",
)


class UsageError(Exception):
    """A mistake in how a command was called; the message says what to pass instead."""


@dataclass(frozen=True)
class GeneratedCommand:
    """A sub-command whose flags tyro generates from config dataclasses (see the module docstring)."""

    name: str
    help: str
    configs: type | Mapping[str, type] | Callable[[], type | Mapping[str, type]]
    execute: Callable[[Any], int | None]
    defaults: Callable[[list[str]], Any] | None = None
    description: str | None = None


def load_command_module(name: str) -> ModuleType:
    """The module `focus_rs.commands.NAME` of the command NAME."""
    return importlib.import_module(f"focus_rs.commands.{name}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; generated commands appear in its help and are parsed by tyro.

    ``only`` registers that one command module (so that a command's run imports no other's).
    """
    parser = argparse.ArgumentParser(
        prog="focus-rs",
        description="FOCUS: causal structure discovery and causal world models for offline RL.",
        epilog="Add --debug to see the traceback of an error. `focus-rs COMMAND --help` lists a command's flags.",
    )
    parser.add_argument("--version", action="version", version=f"focus-rs {focus_rs.__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES if only is None else (only,):
        module = load_command_module(name)
        command = getattr(module, "COMMAND", None)
        if not isinstance(command, GeneratedCommand):
            raise TypeError(f"focus_rs.commands.{name} defines no COMMAND = GeneratedCommand(...)")
        sub = subparsers.add_parser(command.name, help=command.help, add_help=False)
        sub.add_argument("arguments", nargs=argparse.REMAINDER)
        sub.set_defaults(func=lambda args, command=command: run_generated(command, list(args.arguments)))
    return parser


def parse_generated(command: GeneratedCommand, argv: Sequence[str]) -> Any:
    """The config instance tyro parses from `argv` for a generated command."""
    import tyro

    prog = f"focus-rs {command.name}"
    configs = command.configs
    if not isinstance(configs, (type, Mapping)):
        configs = configs()
    if isinstance(configs, Mapping):
        return tyro.extras.subcommand_cli_from_dict(
            dict(configs), prog=prog, description=command.description or command.help, args=list(argv)
        )
    default = command.defaults(list(argv)) if command.defaults is not None else None
    return tyro.cli(configs, args=list(argv), default=default, prog=prog, description=command.description)


def run_generated(command: GeneratedCommand, argv: Sequence[str]) -> int:
    return int(command.execute(parse_generated(command, argv)) or 0)


# ---------------------------------------------------------------------------------------------
# schema sections: a config field stored as a dict of only the given values (TrainConfig.sac) gets
# flags from its dataclass on the command line
def with_schema_sections(cls: type, name: str | None = None) -> type:
    """A subclass of `cls` whose dict fields with a ``schema`` (``module:Class``) are typed as that class."""
    from focus_rs.algos.config import schema_class

    swapped = []
    for f in dataclasses.fields(cls):
        if "schema" in f.metadata:
            schema = schema_class(f.metadata["schema"])
            swapped.append((f.name, schema, dataclasses.field(default_factory=schema)))
    if not swapped:
        return cls
    return dataclasses.make_dataclass(name or cls.__name__, swapped, bases=(cls,), kw_only=True)


def schema_sections_to_dicts(cls: type, parsed: Any, base: Mapping[str, Any]) -> dict[str, Any]:
    """`parsed`'s field values for `cls`, schema sections back as dicts of the values given.

    A section keeps the keys `base` already had and any value that differs from the schema's
    default, so a config written by a run compares equal to the one it came from.
    """
    values = {f.name: getattr(parsed, f.name) for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        if "schema" not in f.metadata:
            continue
        section = getattr(parsed, f.name)
        if not dataclasses.is_dataclass(section):
            continue
        given = dict(base.get(f.name) or {})
        default = typing.cast(Any, type(section))()
        out = {}
        for g in dataclasses.fields(section):
            value = getattr(section, g.name)
            if g.name in given and _same(given[g.name], value):
                out[g.name] = given[g.name]
            elif g.name in given or not _same(value, getattr(default, g.name)):
                out[g.name] = list(value) if isinstance(value, tuple) else value
        values[f.name] = out
    return values


def _same(a: Any, b: Any) -> bool:
    norm = lambda v: list(v) if isinstance(v, (list, tuple)) else v  # noqa: E731
    return bool(norm(a) == norm(b))


# ---------------------------------------------------------------------------------------------
def user_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that mean a user mistake (a bad value, a missing file, a run that exists), not a bug."""
    from focus_rs.errors import FocusError

    errors: list[type[BaseException]] = [UsageError, FocusError, ValueError, OSError]
    try:
        from focus_rs.utils.checkpoint import CheckpointError

        errors.append(CheckpointError)
    except ImportError:
        pass
    try:
        from focus_rs.utils.locking import LockedError

        errors.append(LockedError)
    except ImportError:
        pass
    return tuple(errors)


def _command_name(argv: Sequence[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    from focus_rs.utils.logs import configure_cli_logging

    args_list = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args_list
    args_list = [a for a in args_list if a != "--debug"]
    configure_cli_logging(debug)
    name = _command_name(args_list)
    if name is not None and args_list[0] == name and name not in COMMAND_MODULES:
        close = difflib.get_close_matches(name, COMMAND_MODULES, n=2, cutoff=0.6)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
        print(
            f"focus-rs: error: unknown command {name!r}; {hint}commands: {', '.join(COMMAND_MODULES)}",
            file=sys.stderr,
        )
        return 2
    prog = "focus-rs" if name is None else f"focus-rs {name}"
    try:
        # The module of the command named first is the only one imported.
        known = name is not None and name in COMMAND_MODULES and args_list[0] == name
        command = getattr(load_command_module(name), "COMMAND", None) if known and name is not None else None
        if isinstance(command, GeneratedCommand):
            if isinstance(command.configs, Mapping) and args_list[1:2] and args_list[1] in command.configs:
                prog = f"focus-rs {name} {args_list[1]}"
            return run_generated(command, args_list[1:])
        parser = build_parser(only=name if known else None)
        args = parser.parse_args(args_list)
        if getattr(args, "func", None) is None:
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout has gone (`focus-rs train --help | head`): nothing is wrong, and the
        # interpreter's final flush must not fail again, so stdout is pointed at the null device.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # what a shell reports for a process ended by SIGPIPE
    except user_errors() as exc:
        return report_user_error(prog, exc, debug)


def report_user_error(prog: str, exc: BaseException, debug: bool = False) -> int:
    """Say what went wrong in one line on stderr (``PROG: error: ...``; the traceback too with --debug); exit code 2."""
    if debug:
        traceback.print_exception(exc)
    print(f"{prog}: error: {str(exc) or type(exc).__name__}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    # Run as `python -m focus_rs.cli`, this file is `__main__`; the command modules import
    # `focus_rs.cli`, so dispatch through that module for one GeneratedCommand class.
    from focus_rs.cli import main as package_main

    sys.exit(package_main())
