"""`focus-rs sac`: online SAC with periodic deterministic evaluation.

Writes OUT/checkpoint.pt (atomic, at episode ends), OUT/learning_curve.csv/png and OUT/run.log.
Every SACTrainConfig field is a flag (``--steps``, ``--eval-every``, ``--sac.batch-size``, ...).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from focus_rs.cli import GeneratedCommand


@functools.cache
def cli_class() -> type:
    """The flags' dataclass: SACTrainConfig plus --out and --resume (imported on use: it needs torch)."""
    from focus_rs.policies.training import SACTrainConfig

    @dataclass(kw_only=True)
    class SacCommandConfig(SACTrainConfig):
        """Train SAC online into --out (checkpoint.pt, learning_curve.csv/png, run.log).

        Attributes:
            out: output folder; one that holds a run is continued only with --resume.
            resume: continue from OUT/checkpoint.pt (trajectory settings must agree with it).
            torch_threads: `torch.set_num_threads` for the run (1 on shared 2-core machines).
        """

        out: str
        resume: bool = False
        torch_threads: Annotated[int, tyro.conf.arg(aliases=("--threads",))] = 1

    return SacCommandConfig


def to_train_config(parsed: Any) -> Any:
    from focus_rs.policies.training import SACTrainConfig

    return SACTrainConfig(**{f.name: getattr(parsed, f.name) for f in dataclasses.fields(SACTrainConfig)})


def execute(parsed: Any) -> int:
    """Train and print a JSON summary."""
    from focus_rs.policies.training import train_sac

    result = train_sac(to_train_config(parsed), parsed.out, resume=parsed.resume)
    last = result.curve[-1] if result.curve else None
    summary: dict[str, Any] = {
        "env_id": result.env_id,
        "steps": result.step,
        "stopped_by": result.stopped_by,
        "last_eval": last,
        "out": str(Path(parsed.out).resolve()),
    }
    print(json.dumps(summary, indent=2))
    return 0


COMMAND = GeneratedCommand(
    name="sac",
    help="train SAC online (writes checkpoint.pt, learning_curve.csv/png)",
    configs=cli_class,
    execute=execute,
    description=__doc__,
)
