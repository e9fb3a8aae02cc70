"""MOPO (Yu et al. 2020): SAC on a mix of real and uncertainty-penalised model rollouts.

The world model is any `EnsembleDynamics` -- plain, or causal (FOCUS). Every `rollout_freq`
gradient steps, `rollout_batch_size` states are drawn from the dataset and rolled out for
`rollout_horizon` steps with the current (stochastic) policy; each model reward is penalised by
``penalty_coef * max over elite members of ||std||`` and episodes end where the environment's own
vectorised termination rule says so. The model buffer keeps `model_retain_rounds` rounds.
With ``penalty_source="state"`` the norm runs over the state outputs only, and with
``penalty_kind="max_pairwise_diff"`` the penalty is the elites' disagreement instead of their
predicted std (`uncertainty_penalty`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Literal, cast

import numpy as np
import torch

from focus_rs.policies.replay_buffer import ReplayBuffer
from focus_rs.policies.sac import SACAgent
from focus_rs.world_models.ensemble import PENALTY_KINDS, PENALTY_SOURCES, EnsembleDynamics, uncertainty_penalty

PENALTY_SCALES = ("raw", "data_median")
# Dataset rows the "data_median" penalty scale is measured on (evenly spaced, no RNG drawn).
PENALTY_SCALE_ROWS = 10_000


@dataclass
class MOPOConfig:
    """Settings of the MOPO policy-learning stage.

    Attributes:
        epochs: training epochs (one evaluation and one checkpoint per epoch).
        steps_per_epoch: SAC gradient steps per epoch.
        rollout_freq: gradient steps between two rollout rounds.
        rollout_batch_size: dataset states a rollout round starts from (at most the dataset size).
        rollout_horizon: model steps per rollout (H); None = the dataset's default.
        penalty_coef: lambda, the weight of the uncertainty penalty; None = the dataset's default.
        model_retain_rounds: rollout rounds kept in the model buffer.
        real_ratio: fraction of each SAC batch drawn from the real dataset.
        batch_size: SAC batch size (real + model).
        eval_episodes: evaluation episodes in the real environment per epoch (deterministic).
        penalty_source: which predicted stds the uncertainty penalty measures: "all" (MOPO: the
            norm over the state deltas and the reward) or "state" (the state heads only, so that
            the reward head's spread, e.g. on a rare arrival bonus that no mask shapes, does not
            dominate it). Default "all".
        penalty_scale: "raw" (lambda multiplies the penalty as it is, MOPO) or "data_median"
            (lambda is divided by the median penalty of the fitted model on up to 10,000 evenly
            spaced dataset (state, action) pairs, so lambda is in units of the model's own
            uncertainty on the data: a model that is less uncertain everywhere, e.g. one that
            ignores spurious inputs, is not penalised less for it). Default "raw".
        penalty_kind: what the uncertainty penalty measures, named as in Lu et al. 2021: the
            elites' predicted noise, "max_aleatoric" (MOPO: max over elites of the norm of the
            predicted std), or their disagreement, "max_pairwise_diff" (max over pairs of elites
            of the distance between their predicted means, which grows off the data where the
            predicted stds need not; needs world_model.num_elites >= 2). The two have different
            scales, so a lambda tuned for one does not carry to the other; penalty_scale
            "data_median" puts either in units of the model's own value on the data.
            Default "max_aleatoric".
    """

    epochs: int = 1000
    steps_per_epoch: int = 1000
    rollout_freq: int = 1000
    rollout_batch_size: int = 50_000
    rollout_horizon: int | None = None
    penalty_coef: float | None = None
    model_retain_rounds: int = 5
    real_ratio: float = 0.05
    batch_size: int = 256
    eval_episodes: int = 10
    penalty_source: Literal["all", "state"] = "all"
    penalty_scale: Literal["raw", "data_median"] = "raw"
    penalty_kind: Literal["max_aleatoric", "max_pairwise_diff"] = "max_aleatoric"

    def __post_init__(self) -> None:
        for name in (
            "epochs",
            "steps_per_epoch",
            "rollout_freq",
            "rollout_batch_size",
            "model_retain_rounds",
            "batch_size",
            "eval_episodes",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"mopo.{name} must be >= 1, got {getattr(self, name)}")
        if self.rollout_horizon is not None and self.rollout_horizon < 1:
            raise ValueError(f"mopo.rollout_horizon must be >= 1, got {self.rollout_horizon}")
        if self.penalty_coef is not None and self.penalty_coef < 0:
            raise ValueError(f"mopo.penalty_coef must be >= 0, got {self.penalty_coef}")
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"mopo.real_ratio must be in [0, 1], got {self.real_ratio}")
        if self.penalty_source not in PENALTY_SOURCES:
            raise ValueError(f"mopo.penalty_source must be one of {PENALTY_SOURCES}, got {self.penalty_source!r}")
        if self.penalty_scale not in PENALTY_SCALES:
            raise ValueError(f"mopo.penalty_scale must be one of {PENALTY_SCALES}, got {self.penalty_scale!r}")
        if self.penalty_kind not in PENALTY_KINDS:
            raise ValueError(f"mopo.penalty_kind must be one of {PENALTY_KINDS}, got {self.penalty_kind!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> MOPOConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown mopo option(s) {unknown}; expected some of {sorted(known)}")
        return cls(**values)


def penalized_reward(
    reward: np.ndarray,
    member_std: Any,
    penalty_coef: float,
    obs_dim: int,
    source: str = "all",
    kind: str = "max_aleatoric",
    member_mean: Any = None,
) -> tuple[np.ndarray, np.ndarray]:
    """MOPO's model reward ``r - lambda * uncertainty_penalty(...)`` and the penalty itself.

    reward: (B,) sampled model rewards; member_std, member_mean: (M, B, n_s + 1) the elites'
    predicted stds and means (the means only for ``kind="max_pairwise_diff"``); source and kind:
    the outputs the penalty measures and how (`uncertainty_penalty`). This is what
    `MOPOTrainer.rollout` writes to its model buffer.
    """
    reward = np.asarray(reward, dtype=np.float32)
    mean = None if member_mean is None else np.asarray(member_mean, dtype=np.float32)
    penalty = uncertainty_penalty(np.asarray(member_std, dtype=np.float32), obs_dim, source, kind, mean)
    if penalty.shape != reward.shape:
        raise ValueError(f"member_std covers {penalty.shape[0]} rows but reward has {reward.shape[0]}")
    return reward - penalty_coef * penalty, penalty


@torch.inference_mode()
def median_data_penalty(
    model: EnsembleDynamics, observations: Any, actions: Any, obs_dim: int, source: str, kind: str = "max_aleatoric"
) -> float:
    """The model's median uncertainty penalty (of ``kind``) on dataset pairs, from the elites' outputs
    (no sampling, no RNG)."""
    rows = np.unique(np.linspace(0, len(observations) - 1, num=min(PENALTY_SCALE_ROWS, len(observations))).astype(int))
    obs = torch.as_tensor(np.asarray(observations, dtype=np.float32)[rows], device=model.device)
    act = torch.as_tensor(np.asarray(actions, dtype=np.float32)[rows], device=model.device)
    model.eval()
    mean, logvar = model(obs, act, model.elites)
    median = float(torch.median(uncertainty_penalty(torch.exp(0.5 * logvar), obs_dim, source, kind, mean)).cpu())
    if not np.isfinite(median) or median <= 0:
        raise ValueError(f"mopo.penalty_scale 'data_median' needs a positive median penalty on the data, got {median}")
    return median


class MOPOTrainer:
    """The MOPO loop around one SAC agent, one world model and the real data.

    Args:
        agent: the SAC agent being trained.
        model: a fitted world model.
        real_buffer: the offline dataset as a `ReplayBuffer`.
        termination: vectorised ``f(obs, act, next_obs) -> bool array`` (the env's rule).
        config: `MOPOConfig` with horizon and penalty resolved (not None).
        seed: seeds the rollout start sampling and the model buffer.
    """

    def __init__(
        self,
        agent: SACAgent,
        model: EnsembleDynamics,
        real_buffer: ReplayBuffer,
        termination: Callable[[Any, Any, Any], Any],
        config: MOPOConfig,
        seed: int,
    ):
        if config.rollout_horizon is None or config.penalty_coef is None:
            raise ValueError("MOPOTrainer needs mopo.rollout_horizon and mopo.penalty_coef resolved (not None)")
        elites = getattr(model, "elites", None)
        if config.penalty_kind == "max_pairwise_diff" and elites is not None and len(elites) < 2:
            raise ValueError(
                f"mopo.penalty_kind 'max_pairwise_diff' needs a model with at least 2 elites, got {len(elites)}"
            )
        self.agent, self.model, self.real, self.termination, self.config = (
            agent,
            model,
            real_buffer,
            termination,
            config,
        )
        self.rollout_batch = min(config.rollout_batch_size, len(real_buffer))
        capacity = self.rollout_batch * config.rollout_horizon * config.model_retain_rounds
        self.model_buffer = ReplayBuffer(agent.obs_dim, agent.act_dim, capacity, seed=seed + 1)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.num_steps = 0
        self.last_rollout: dict[str, float] = {}
        # lambda as applied: in penalty units, or in units of the model's median penalty on the data.
        self.penalty_coef = float(config.penalty_coef)
        self.data_penalty_median: float | None = None
        if config.penalty_scale == "data_median":
            self.data_penalty_median = median_data_penalty(
                model,
                real_buffer.observations[: len(real_buffer)],
                real_buffer.actions[: len(real_buffer)],
                agent.obs_dim,
                config.penalty_source,
                config.penalty_kind,
            )
            self.penalty_coef = float(config.penalty_coef) / self.data_penalty_median

    def rollout(self) -> dict[str, float]:
        """One rollout round from dataset states into the model buffer; returns statistics."""
        cfg = self.config
        starts = self.rng.integers(0, len(self.real), size=self.rollout_batch)
        obs = self.real.observations[starts].astype(np.float32)
        added, rewards, penalties, terminated = 0, [], [], 0
        # __init__ refuses a config whose rollout_horizon is still None.
        for _ in range(cast(int, cfg.rollout_horizon)):
            act = self.agent.act(obs).astype(np.float32)
            pred = self.model.predict(obs, act)
            next_obs = pred.next_obs
            finite = np.isfinite(next_obs).all(axis=1) & np.isfinite(pred.reward)
            reward, penalty = penalized_reward(
                pred.reward,
                pred.member_std,
                self.penalty_coef,
                self.agent.obs_dim,
                cfg.penalty_source,
                cfg.penalty_kind,
                pred.member_mean,
            )
            done = np.asarray(self.termination(obs, act, next_obs), dtype=bool)
            keep = finite  # a non-finite prediction is never stored (it would poison SAC)
            self.model_buffer.add_batch(
                obs[keep], act[keep], reward[keep], next_obs[keep], done[keep].astype(np.float32)
            )
            added += int(keep.sum())
            rewards.append(pred.reward[keep])
            penalties.append(penalty[keep])
            terminated += int((done & keep).sum())
            alive = keep & ~done
            if not alive.any():
                break
            obs = next_obs[alive]
        self.last_rollout = {
            "rollout_transitions": float(added),
            "rollout_reward_mean": float(np.concatenate(rewards).mean()) if added else float("nan"),
            "rollout_penalty_mean": float(np.concatenate(penalties).mean()) if added else float("nan"),
            "rollout_terminated": float(terminated),
        }
        if self.data_penalty_median is not None:
            self.last_rollout["penalty_data_median"] = self.data_penalty_median
            self.last_rollout["penalty_coef_applied"] = self.penalty_coef
        return self.last_rollout

    def _mixed_batch(self) -> dict[str, torch.Tensor]:
        cfg = self.config
        n_real = int(round(cfg.batch_size * cfg.real_ratio))
        n_model = cfg.batch_size - n_real
        if len(self.model_buffer) == 0:
            n_real, n_model = cfg.batch_size, 0
        parts = []
        if n_real:
            parts.append(self.real.sample(n_real, self.agent.device))
        if n_model:
            parts.append(self.model_buffer.sample(n_model, self.agent.device))
        return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    def train_steps(self, steps: int, on_step: Callable[[int], None] | None = None) -> dict[str, float]:
        """`steps` SAC updates on mixed batches, rolling out every `rollout_freq` steps."""
        sums: dict[str, float] = {}
        for _ in range(steps):
            if self.num_steps % self.config.rollout_freq == 0:
                self.rollout()
            info = self.agent.update(self._mixed_batch())
            for k, v in info.items():
                sums[k] = sums.get(k, 0.0) + v
            self.num_steps += 1
            if on_step is not None:
                on_step(1)
        out = {k: v / max(steps, 1) for k, v in sums.items()}
        out.update(self.last_rollout)
        return out

    def state_dict(self) -> dict[str, Any]:
        """Resumable state of the loop (the agent and the model are saved by the caller)."""
        return {
            "model_buffer": self.model_buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "num_steps": self.num_steps,
            "last_rollout": dict(self.last_rollout),
            "model_sample_generator": self.model.sample_generator.get_state(),
            "real_rng": self.real.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model_buffer.load_state_dict(state["model_buffer"])
        self.rng.bit_generator.state = state["rng"]
        self.num_steps = int(state["num_steps"])
        self.last_rollout = dict(state["last_rollout"])
        self.model.sample_generator.set_state(state["model_sample_generator"])
        self.real.rng.bit_generator.state = state["real_rng"]
