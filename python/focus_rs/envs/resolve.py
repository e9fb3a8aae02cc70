"""Any gymnasium environment by id, with the termination rule model rollouts need.

`resolve_any_env(name_or_id, termination_fn=None)` finds the env and its rule before any work starts:

- the shipped envs ("car", "pendulum" and their ids): their own rules;
- MuJoCo locomotion ids (Hopper, Walker2d, Ant, Humanoid, InvertedDoublePendulum; v4 and v5) and
  MountainCarContinuous-v0: the env's own healthy/goal condition written on the observation (see
  `focus_rs.envs.termination`);
- envs that never terminate, only truncate (HalfCheetah, Swimmer, Reacher, Pusher, HumanoidStandup,
  Pendulum-v1): a rule that always says False;
- any other registered gymnasium id: a `termination_fn` the caller passes, else a ValueError that
  says so (raised here, before a structure sweep or a model fit).

A user-given `termination_fn` always wins; it is tried once on a small batch here so that a wrong
signature or return shape fails up front.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from focus_rs.envs.termination import (
    LOCOMOTION_RULES,
    NEVER_TERMINATING,
    TerminationFn,
    locomotion_rule,
    never_terminates,
    termination_fn_for,
)

_VERSIONED = re.compile(r"^(?:(?P<namespace>[\w.-]+)/)?(?P<name>[\w.-]+?)-v(?P<version>\d+)$")
# The locomotion rules index the observation of these versions' default arguments.
_RULE_VERSIONS = {"MountainCarContinuous": {"0"}}
_DEFAULT_RULE_VERSIONS = {"4", "5"}


@dataclass(frozen=True)
class ResolvedEnv:
    """An env id with its termination rule and widths.

    termination: "known" (the shipped or gymnasium env's own rule), "never" (the env only
    truncates) or "user" (the caller's `termination_fn`).
    """

    env_id: str
    termination_fn: TerminationFn
    termination: str
    obs_dim: int
    act_dim: int

    def make(self, **kwargs: Any) -> Any:
        """A fresh env (`focus_rs.envs.make_env` for the shipped envs, `gymnasium.make` otherwise)."""
        from focus_rs.utils.gym_helpers import make_any_env

        return make_any_env(self.env_id, **kwargs)

    def check_dataset(self, dataset: Any, source: str = "dataset") -> None:
        """Raise ValueError if the dataset's observation or action width differs from this env's."""
        check_dataset_matches_env(dataset, self, source=source)


def _base_name(env_id: str) -> tuple[str | None, str]:
    match = _VERSIONED.match(env_id)
    if match is None or match.group("namespace") is not None:
        return None, ""
    return match.group("name"), match.group("version")


def _resolve_id(name_or_id: str) -> str:
    import gymnasium

    from focus_rs.envs import ENV_IDS, register_envs

    if not isinstance(name_or_id, str) or not name_or_id:
        raise TypeError(f"env must be a non-empty str (a short name or a gymnasium id), got {name_or_id!r}")
    if name_or_id in ENV_IDS:
        return ENV_IDS[name_or_id]
    register_envs()
    if name_or_id in gymnasium.registry:
        return name_or_id
    known = list(ENV_IDS) + list(gymnasium.registry)
    close = difflib.get_close_matches(name_or_id, known, n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(f"unknown env {name_or_id!r}: not {sorted(ENV_IDS)} nor a registered gymnasium id{hint}")


def _spaces(env_id: str) -> tuple[int, int]:
    from gymnasium import spaces

    from focus_rs.utils.gym_helpers import make_any_env

    try:
        env = make_any_env(env_id)
    except Exception as exc:  # a missing optional dependency (box2d, mujoco), a broken entry point
        raise ValueError(f"env {env_id!r} cannot be made: {type(exc).__name__}: {exc}") from exc
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"env {env_id!r} has observation space {obs_space}; a flat Box is needed")
    if not isinstance(act_space, spaces.Box) or len(act_space.shape) != 1:
        raise ValueError(f"env {env_id!r} has action space {act_space}; SAC and MOPO need a flat (continuous) Box")
    return int(obs_space.shape[0]), int(act_space.shape[0])


def _check_user_rule(rule: Any, env_id: str, obs_dim: int, act_dim: int) -> TerminationFn:
    if not callable(rule):
        raise TypeError(
            f"termination_fn must be callable f(obs, act, next_obs) -> bool array, got {type(rule).__name__}"
        )
    obs = np.zeros((2, obs_dim), dtype=np.float32)
    act = np.zeros((2, act_dim), dtype=np.float32)
    try:
        out = np.asarray(rule(obs, act, obs))
    except Exception as exc:
        raise ValueError(
            f"termination_fn for {env_id!r} failed on a batch of 2 observations of width {obs_dim} "
            f"(expected f(obs, act, next_obs) -> bool array of shape (2,)): {type(exc).__name__}: {exc}"
        ) from exc
    if out.shape != (2,) or out.dtype.kind not in "biu":
        raise ValueError(
            f"termination_fn for {env_id!r} returned dtype {out.dtype} and shape {out.shape} for a batch of 2; "
            "expected a bool array of shape (2,)"
        )
    return rule


def resolve_any_env(name_or_id: str, termination_fn: TerminationFn | None = None) -> ResolvedEnv:
    """The env `name_or_id` and its termination rule (see the module docstring); errors up front.

    Raises ValueError for an unknown id (with close matches), an env that cannot be made, a
    non-Box space, or an env with no known rule and no `termination_fn`.
    """
    from focus_rs.envs import ENV_IDS

    env_id = _resolve_id(name_or_id)
    obs_dim, act_dim = _spaces(env_id)
    if termination_fn is not None:
        return ResolvedEnv(env_id, _check_user_rule(termination_fn, env_id, obs_dim, act_dim), "user", obs_dim, act_dim)
    if env_id in ENV_IDS.values():
        return ResolvedEnv(env_id, termination_fn_for(env_id), "known", obs_dim, act_dim)
    name, version = _base_name(env_id)
    if name in LOCOMOTION_RULES and version in _RULE_VERSIONS.get(name, _DEFAULT_RULE_VERSIONS):
        return ResolvedEnv(env_id, locomotion_rule(name, obs_dim, env_id), "known", obs_dim, act_dim)
    if name in NEVER_TERMINATING:
        return ResolvedEnv(env_id, never_terminates(obs_dim, env_id), "never", obs_dim, act_dim)
    raise ValueError(
        f"no termination rule is known for env {env_id!r}; pass termination_fn=f(obs, act, next_obs) -> bool "
        "array (focus_rs.train(..., termination_fn=...)), or use an env whose rule is built in "
        f"({', '.join(sorted(ENV_IDS))}, {', '.join(LOCOMOTION_RULES)}, or the never-terminating "
        f"{', '.join(NEVER_TERMINATING)})"
    )


def check_dataset_matches_env(dataset: Any, env: ResolvedEnv | str, source: str = "dataset") -> None:
    """Raise ValueError, before any work, if the dataset's widths are not the env's.

    `dataset`: a `TransitionDataset` (or anything with `obs_dim` and `act_dim`); `env`: a
    `ResolvedEnv` or a name/id (resolved with its default rule). For a dataset that names no env
    this is the only check that the env chosen to evaluate in fits the data.
    """
    resolved = env if isinstance(env, ResolvedEnv) else resolve_any_env(env)
    obs_dim, act_dim = int(dataset.obs_dim), int(dataset.act_dim)
    if (obs_dim, act_dim) != (resolved.obs_dim, resolved.act_dim):
        named = dataset.metadata.get("env_id") if hasattr(dataset, "metadata") else None
        of = f" (made with {named})" if named else ""
        raise ValueError(
            f"{source}{of} has observations of width {obs_dim} and actions of width {act_dim}, but env "
            f"{resolved.env_id!r} has {resolved.obs_dim} and {resolved.act_dim}; pass the env the data came from"
        )
