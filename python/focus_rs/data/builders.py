"""Dataset builders: random, medium, medium-replay and mixed-X (the paper's three offline data kinds plus its mixes).

- random: uniform random actions.
- medium: the SAC policy at the FIRST evaluation of an online run whose mean normalised score reaches
  40 (car) or whose mean return reaches 300 (InvertedPendulum), rolled out with sampled actions.
- medium-replay: that run's replay buffer up to the same moment (its size is whatever the buffer
  held; the `size` argument does not apply).
- mixed-X: all of medium (`size` transitions) plus X% of medium-replay (round(X/100 * len(replay))
  transitions), taken as whole episodes in a seeded random order, the last one cut to the count.

Determinism: the same (env, kind, size, seed) gives the same bytes. random depends only on numpy
and the env; the SAC-based kinds also need the same machine, torch build and thread count (see
`focus_rs.policies.sac`). Episodes cut by the dataset size or by mixing end with `timeouts=True`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.data.dataset import TransitionDataset, concatenate
from focus_rs.utils.gym_helpers import make_any_env, reference_returns_or_none, resolve_any_env_id
from focus_rs.utils.seeding import derive_seed, numpy_generator

BASE_KINDS: tuple[str, ...] = ("random", "medium", "medium-replay")
_MIXED = re.compile(r"^mixed-(\d+(?:\.\d+)?)$")
CAR_SPEC_VERSION = "car-v0"


def parse_kind(kind: str) -> tuple[str, float | None]:
    """("random" | "medium" | "medium-replay", None) or ("mixed", X) for "mixed-X", 0 <= X <= 100."""
    if not isinstance(kind, str):
        raise TypeError(f"kind must be a str, got {type(kind).__name__}")
    if kind in BASE_KINDS:
        return kind, None
    match = _MIXED.match(kind)
    if match:
        ratio = float(match.group(1))
        if ratio > 100.0:
            raise ValueError(f"kind {kind!r}: the mixing percentage must be in [0, 100]")
        return "mixed", ratio
    raise ValueError(f"unknown dataset kind {kind!r}; expected one of {list(BASE_KINDS)} or 'mixed-X' (X in [0, 100])")


@dataclass
class MediumSourceConfig:
    """The online SAC run behind medium, medium-replay and mixed-X.

    score_threshold: mean normalised score that defines "medium" (None: 40 for the car).
    return_threshold: mean raw return that defines "medium" (None: 300 for InvertedPendulum); for
        other envs one of the two thresholds must be given.
    max_steps: give up (ValueError) if no evaluation reached the threshold after this many steps.
    eval_every, eval_episodes, start_steps, update_after: as in `SACTrainConfig` (evaluations are
        frequent so that "first evaluation above the threshold" lands close to the threshold).
    """

    score_threshold: float | None = None
    return_threshold: float | None = None
    max_steps: int = 100_000
    eval_every: int = 500
    eval_episodes: int = 10
    start_steps: int = 1_000
    update_after: int = 1_000
    sac: dict[str, Any] = field(default_factory=dict)

    def thresholds_for(self, env_id: str) -> tuple[float | None, float | None]:
        """(score threshold, return threshold) actually used for `env_id`."""
        from focus_rs.envs import ENV_IDS

        if self.score_threshold is not None or self.return_threshold is not None:
            return self.score_threshold, self.return_threshold
        if env_id == ENV_IDS["car"]:
            return 40.0, None
        if env_id == ENV_IDS["pendulum"]:
            return None, 300.0
        raise ValueError(f"env {env_id!r} has no default medium threshold; set score_threshold or return_threshold")


def _base_metadata(env_id: str, kind: str, seed: int, size: int) -> dict[str, Any]:
    import focus_rs
    from focus_rs.envs import ENV_IDS

    refs = reference_returns_or_none(env_id)
    return {
        "env_id": env_id,
        "kind": kind,
        "seed": int(seed),
        "size": int(size),
        "random_return": None if refs is None else float(refs[0]),
        "expert_return": None if refs is None else float(refs[1]),
        "spec_version": CAR_SPEC_VERSION if env_id == ENV_IDS["car"] else None,
        "package_version": focus_rs.__version__,
    }


def _rollout(env: Any, policy: Any, size: int, seed: int, label: str, progress: bool) -> dict[str, np.ndarray]:
    """`size` transitions from episodes reset with seeds derived from (seed, label, episode)."""
    from focus_rs.utils.logs import progress_bar

    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    out = {
        "observations": np.zeros((size, obs_dim), np.float32),
        "actions": np.zeros((size, act_dim), np.float32),
        "rewards": np.zeros(size, np.float32),
        "next_observations": np.zeros((size, obs_dim), np.float32),
        "terminals": np.zeros(size, bool),
        "timeouts": np.zeros(size, bool),
    }
    episode, t = 0, 0
    bar = progress_bar(size, f"rollout {label}", enabled=progress, unit="step")
    try:
        while t < size:
            obs, _ = env.reset(seed=derive_seed(seed, label, episode))
            done = False
            while not done and t < size:
                action = np.asarray(policy(obs), dtype=np.float64).reshape(act_dim)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                out["observations"][t] = obs
                out["actions"][t] = action
                out["rewards"][t] = reward
                out["next_observations"][t] = next_obs
                out["terminals"][t] = terminated
                out["timeouts"][t] = truncated
                obs, done, t = next_obs, bool(terminated or truncated), t + 1
                bar.update(1)
            episode += 1
    finally:
        bar.close()
    if size:
        out["timeouts"][-1] |= not out["terminals"][-1]  # the size cut truncates the last episode
    return out


def build_random(env_name: str, size: int, seed: int, progress: bool = False) -> TransitionDataset:
    """Uniform random actions on fresh seeded episodes."""
    env_id = resolve_any_env_id(env_name)
    env = make_any_env(env_id)
    try:
        rng = numpy_generator(seed, "random_actions")
        low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        arrays = _rollout(env, lambda _obs: rng.uniform(low, high), size, seed, "random_episode", progress)
    finally:
        env.close()
    return TransitionDataset(**arrays, metadata=_base_metadata(env_id, "random", seed, size))


# ------------------------------------------------------------------ the SAC source
@dataclass
class MediumSource:
    """The SAC run snapshot at the medium threshold: agent state, replay contents and the curve."""

    env_id: str
    seed: int
    step: int
    agent_state: dict[str, Any]
    replay: dict[str, np.ndarray]
    curve: list[dict[str, float]]


def _cache_file(cache_dir: Path, env_id: str, seed: int, config: MediumSourceConfig) -> Path:
    import focus_rs

    # Keyed by everything that shapes the run; delete the cache folder after changing SAC code.
    key = json.dumps({"env": env_id, "seed": seed, "version": focus_rs.__version__, **asdict(config)}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_dir / f"{env_id.replace('/', '_')}-seed{seed}-{digest}.pt"


def medium_source(
    env_name: str,
    seed: int,
    config: MediumSourceConfig | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> MediumSource:
    """Run (or load from `cache_dir`) the online SAC run up to its first medium-level evaluation."""
    from focus_rs.policies.sac import SACConfig
    from focus_rs.policies.training import SACTrainConfig, run_sac
    from focus_rs.utils.checkpoint import atomic_save, load_checkpoint

    config = config or MediumSourceConfig()
    env_id = resolve_any_env_id(env_name)
    score_thr, return_thr = config.thresholds_for(env_id)
    cache_path = _cache_file(Path(cache_dir), env_id, seed, config) if cache_dir is not None else None
    if cache_path is not None and cache_path.is_file():
        c = load_checkpoint(cache_path, ("env_id", "seed", "step", "agent_state", "replay", "curve"))
        return MediumSource(c["env_id"], c["seed"], c["step"], c["agent_state"], c["replay"], c["curve"])

    def reached(row: dict[str, float]) -> bool:
        if score_thr is not None and row["normalized_score"] >= score_thr:
            return True
        return return_thr is not None and row["eval_return_mean"] >= return_thr

    train_cfg = SACTrainConfig(
        env=env_id,
        steps=config.max_steps,
        seed=seed,
        eval_every=config.eval_every,
        eval_episodes=config.eval_episodes,
        start_steps=config.start_steps,
        update_after=config.update_after,
        checkpoint_every=0,
        progress=progress,
        sac=SACConfig(**config.sac),
    )
    result = run_sac(train_cfg, out_dir=None, stop_when=reached)
    if result.stopped_by != "stop_when":
        best = max((r["eval_return_mean"] for r in result.curve), default=float("nan"))
        raise ValueError(
            f"SAC on {env_id} (seed {seed}) did not reach the medium threshold "
            f"(score {score_thr}, return {return_thr}) within {config.max_steps} steps; best mean return {best:.1f}"
        )
    replay = result.buffer.ordered_arrays()
    source = MediumSource(env_id, seed, result.step, result.agent.state_dict(), replay, result.curve)
    if cache_path is not None:
        atomic_save(asdict(source), cache_path)
    return source


def _eval_summary(source: MediumSource) -> dict[str, float]:
    """The evaluation that defined "medium", without its wall time (so metadata stays reproducible)."""
    return {k: v for k, v in source.curve[-1].items() if k != "wall_time_s"}


def _replay_dataset(source: MediumSource, seed: int) -> TransitionDataset:
    r = source.replay
    arrays = {
        "observations": r["observations"],
        "actions": r["actions"],
        "rewards": r["rewards"],
        "next_observations": r["next_observations"],
        "terminals": r["terminals"].astype(bool),
        "timeouts": r["timeouts"].astype(bool),
    }
    if len(arrays["rewards"]):
        arrays["timeouts"] = arrays["timeouts"].copy()
        arrays["timeouts"][-1] |= not arrays["terminals"][-1]  # the run stopped mid-episode
    meta = _base_metadata(source.env_id, "medium-replay", seed, len(arrays["rewards"]))
    meta["sac_step"] = int(source.step)
    meta["sac_eval"] = _eval_summary(source)
    return TransitionDataset(**{k: np.ascontiguousarray(v) for k, v in arrays.items()}, metadata=meta)


def _medium_dataset(source: MediumSource, size: int, seed: int, progress: bool) -> TransitionDataset:
    from focus_rs.policies.sac import SACAgent

    agent = SACAgent.from_state_dict(source.agent_state)
    agent.reseed_sampling(derive_seed(seed, "medium_actions"))
    env = make_any_env(source.env_id)
    try:
        arrays = _rollout(env, lambda obs: agent.act(obs, deterministic=False), size, seed, "medium_episode", progress)
    finally:
        env.close()
    meta = _base_metadata(source.env_id, "medium", seed, size)
    meta["sac_step"] = int(source.step)
    meta["sac_eval"] = _eval_summary(source)
    return TransitionDataset(**arrays, metadata=meta)


def mix_datasets(medium: TransitionDataset, replay: TransitionDataset, percent: float, seed: int) -> TransitionDataset:
    """All of `medium` plus round(percent/100 * len(replay)) transitions of `replay`.

    The replay part is whole episodes in a random order drawn from (seed, "mixed"), the last one cut
    to the exact count (and flagged as a timeout).
    """
    if not 0.0 <= percent <= 100.0:
        raise ValueError(f"percent must be in [0, 100], got {percent}")
    target = int(round(percent / 100.0 * len(replay)))
    slices = replay.episode_slices()
    order = numpy_generator(seed, "mixed").permutation(len(slices))
    rows: list[np.ndarray] = []
    taken = 0
    for i in order:
        if taken >= target:
            break
        sl = slices[int(i)]
        idx = np.arange(sl.start, sl.stop)[: target - taken]
        rows.append(idx)
        taken += idx.size
    index = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    part = {k: v[index].copy() for k, v in replay.arrays().items()}
    if index.size:
        part["timeouts"][-1] |= not part["terminals"][-1]
    replay_part = TransitionDataset(**part, metadata={})
    meta = dict(medium.metadata)
    kind = f"mixed-{percent:g}"
    meta.update(
        kind=kind,
        size=len(medium) + target,
        medium_size=len(medium),
        replay_size=target,
        replay_source_size=len(replay),
        mix_percent=float(percent),
    )
    return concatenate([medium, replay_part], meta)


def make_dataset(
    env: str,
    kind: str,
    size: int = 100_000,
    seed: int = 0,
    *,
    source_config: MediumSourceConfig | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> TransitionDataset:
    """Build a dataset: kind "random", "medium", "medium-replay" or "mixed-X" (see the module doc).

    env: "car", "pendulum" or a registered Gymnasium id. size: transitions (medium-replay: ignored,
    the replay buffer's length; mixed-X: the medium part). seed: root seed of the SAC run and the
    rollouts. source_config: the SAC run behind the medium kinds. cache_dir: reuse that run across
    calls (medium, medium-replay and mixed-X of one seed then share one run).
    """
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size <= 0:
        raise ValueError(f"size must be a positive int, got {size!r}")
    base, percent = parse_kind(kind)
    if base == "random":
        return build_random(env, int(size), seed, progress)
    source = medium_source(env, seed, source_config, cache_dir, progress)
    if base == "medium-replay":
        return _replay_dataset(source, seed)
    medium = _medium_dataset(source, int(size), seed, progress)
    if base == "medium":
        return medium
    assert percent is not None
    return mix_datasets(medium, _replay_dataset(source, seed), percent, seed)
