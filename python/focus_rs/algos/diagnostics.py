"""Where MOPO's uncertainty penalty comes from, and how good the model is where the policy goes.

These measure a trained world model (and a trained policy) without training anything:

* `penalty_breakdown`: the penalty ``max over elites of ||std||`` split into the state heads'
  part and the reward head's part, per row.
* `policy_rollouts`: model rollouts with the policy's own actions, as MOPO generates them, with
  every visited (state, action), the penalties and the terminations of each step.
* `model_error_along_rollouts`: the model's mean prediction against the environment's noise-free
  next state (and reward) on the rollout's own (state, action) pairs, step by step.
* `compare_penalties`: several models' penalties on the same states and actions (e.g. FOCUS's
  mask against the all-ones mask on one policy's rollout states), so a penalty coefficient can be
  read against each model's own scale.
* `value_overestimation`: the critic's Q on real-environment states against the discounted
  return the policy really collects from them.
* `model_based_return`: a selection criterion that needs no real-environment return: the
  policy's discounted return in the model's mean prediction, plain and MOPO-penalised.
* `load_run`: the world model, the policy and the settings of a saved run directory.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from focus_rs.policies.sac import SACAgent
from focus_rs.world_models.ensemble import EnsembleDynamics

_AGENT_KEYS = ("obs_dim", "act_dim", "actor", "critic", "config", "seed")


@dataclass
class PenaltyBreakdown:
    """The uncertainty penalty of B (state, action) rows, split by output head.

    Attributes:
        total: max over elites of the norm over all outputs (MOPO's penalty), (B,).
        state: max over elites of the norm over the n_s state outputs, (B,).
        reward: max over elites of the reward's std, (B,).
        reward_share: for the elite attaining ``total``, the reward's share of the squared norm
            (reward std^2 / sum of all std^2), (B,): 1 = all of the penalty is the reward head's.
    """

    total: np.ndarray
    state: np.ndarray
    reward: np.ndarray
    reward_share: np.ndarray

    def summary(self) -> dict[str, float]:
        """Means of each part and the fraction of rows whose penalty is mostly the reward head's."""
        return {
            "penalty_total_mean": float(self.total.mean()),
            "penalty_state_mean": float(self.state.mean()),
            "penalty_reward_mean": float(self.reward.mean()),
            "reward_share_mean": float(self.reward_share.mean()),
            "rows_mostly_reward": float((self.reward_share > 0.5).mean()),
            "rows": float(self.total.shape[0]),
        }


def breakdown_from_std(member_std: Any, obs_dim: int) -> PenaltyBreakdown:
    """`PenaltyBreakdown` of predicted stds (M, B, n_s + 1), the last column the reward's."""
    std = np.asarray(member_std, dtype=np.float64)
    if std.ndim != 3 or std.shape[2] != obs_dim + 1:
        raise ValueError(f"member_std must be (members, B, obs_dim + 1 = {obs_dim + 1}), got {std.shape}")
    squared = std**2
    total_sq = squared.sum(axis=2)
    worst = total_sq.argmax(axis=0)
    rows = np.arange(std.shape[1])
    share = squared[worst, rows, -1] / np.maximum(total_sq[worst, rows], np.finfo(np.float64).tiny)
    return PenaltyBreakdown(
        total=np.sqrt(total_sq.max(axis=0)),
        state=np.sqrt(squared[:, :, :obs_dim].sum(axis=2).max(axis=0)),
        reward=std[:, :, -1].max(axis=0),
        reward_share=share,
    )


def penalty_breakdown(model: EnsembleDynamics, observations: Any, actions: Any) -> PenaltyBreakdown:
    """The model's penalty on (observations, actions), split into state and reward heads."""
    obs, act = _rows(model, observations, actions)
    mean, logvar = _member_outputs(model, obs, act)
    return breakdown_from_std(torch.exp(0.5 * logvar).numpy(), model.obs_dim)


def compare_penalties(
    models: Mapping[str, EnsembleDynamics], observations: Any, actions: Any
) -> dict[str, PenaltyBreakdown]:
    """Each model's `penalty_breakdown` on the same rows (e.g. {"focus": m1, "mopo": m2})."""
    if not models:
        raise ValueError("compare_penalties needs at least one model")
    return {name: penalty_breakdown(model, observations, actions) for name, model in models.items()}


@dataclass
class RolloutTrace:
    """Model rollouts of a policy, flattened over steps (row i was generated at ``step[i]``).

    Attributes:
        step: rollout step of each row (0 = from a dataset state), (R,).
        observations, actions, next_observations: visited states, the policy's actions and the
            model's sampled next states, (R, n_s) / (R, n_a) / (R, n_s).
        rewards: the model's sampled (unpenalised) rewards, (R,).
        terminals: True where the environment's termination rule ends the rollout, (R,).
        penalty: `PenaltyBreakdown` of every row.
        started: number of rollouts (start states).
    """

    step: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    next_observations: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    penalty: PenaltyBreakdown
    started: int

    def termination_rates(self) -> np.ndarray:
        """Per step h: the fraction of rollouts still running at h that terminate at h."""
        steps = int(self.step.max()) + 1 if self.step.size else 0
        alive = np.bincount(self.step, minlength=steps)
        ended = np.bincount(self.step, weights=self.terminals.astype(np.float64), minlength=steps)
        return ended / np.maximum(alive, 1)

    def summary(self) -> dict[str, Any]:
        rates = self.termination_rates()
        ended = float(self.terminals.sum())
        return {
            "rollouts": self.started,
            "transitions": int(self.step.size),
            "terminated_fraction": ended / max(self.started, 1),
            "termination_rate_per_step": [float(r) for r in rates],
            "model_reward_mean": float(self.rewards.mean()) if self.rewards.size else float("nan"),
            **self.penalty.summary(),
        }


def policy_rollouts(
    agent: SACAgent,
    model: EnsembleDynamics,
    start_observations: Any,
    horizon: int,
    termination: Callable[[Any, Any, Any], Any],
    seed: int = 0,
    deterministic: bool = False,
) -> RolloutTrace:
    """Roll the policy out in the model from ``start_observations`` for ``horizon`` steps.

    As in MOPO's rollouts, a branch stops where ``termination(obs, act, next_obs)`` is True or the
    prediction is not finite. ``seed`` reseeds the agent's and the model's sampling generators, so
    the trace is reproducible (their previous sampling state is not kept).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    obs = np.asarray(start_observations, dtype=np.float32)
    if obs.ndim != 2 or obs.shape[1] != model.obs_dim or obs.shape[0] < 1:
        raise ValueError(f"start_observations must be (N >= 1, {model.obs_dim}), got {obs.shape}")
    agent.reseed_sampling(seed)
    model.sample_generator.manual_seed(int(seed) + 1)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("step", "obs", "act", "next", "reward", "done", "std")}
    started = obs.shape[0]
    for h in range(horizon):
        act = agent.act(obs, deterministic=deterministic).astype(np.float32)
        pred = model.predict(obs, act)
        finite = np.isfinite(pred.next_obs).all(axis=1) & np.isfinite(pred.reward)
        done = np.asarray(termination(obs, act, pred.next_obs), dtype=bool) & finite
        parts["step"].append(np.full(int(finite.sum()), h, dtype=np.int64))
        parts["obs"].append(obs[finite])
        parts["act"].append(act[finite])
        parts["next"].append(pred.next_obs[finite])
        parts["reward"].append(pred.reward[finite])
        parts["done"].append(done[finite])
        parts["std"].append(pred.member_std[:, finite])
        alive = finite & ~done
        if not alive.any():
            break
        obs = pred.next_obs[alive]
    return RolloutTrace(
        step=np.concatenate(parts["step"]),
        observations=np.concatenate(parts["obs"]),
        actions=np.concatenate(parts["act"]),
        next_observations=np.concatenate(parts["next"]),
        rewards=np.concatenate(parts["reward"]),
        terminals=np.concatenate(parts["done"]),
        penalty=breakdown_from_std(np.concatenate(parts["std"], axis=1), model.obs_dim),
        started=started,
    )


# Fixed, not the run's rollout horizon H, so that runs with different H compare on one scale.
SELECTION_HORIZON = 20
SELECTION_STARTS = 1000


def selection_start_rows(n_rows: int, count: int = SELECTION_STARTS) -> np.ndarray:
    """``count`` evenly spaced dataset rows (no RNG is drawn, so training is left untouched)."""
    if n_rows < 1:
        raise ValueError("selection needs at least one dataset row")
    return np.unique(np.linspace(0, n_rows - 1, num=min(count, n_rows)).round().astype(np.int64))


@torch.inference_mode()
def model_based_return(
    act_fn: Callable[[np.ndarray], np.ndarray],
    model: EnsembleDynamics,
    start_observations: Any,
    termination: Callable[[Any, Any, Any], Any],
    penalty_coef: float,
    penalty_source: str = "all",
    horizon: int = SELECTION_HORIZON,
    gamma: float = 0.99,
    *,
    penalty_kind: str = "max_aleatoric",
) -> dict[str, float]:
    """A model-based selection criterion: the policy's return in the world model, plain and penalised.

    From each start state the deterministic policy ``act_fn`` is rolled out for ``horizon`` steps
    in the elites' *mean* prediction (no sampling, so neither the model's nor the agent's random
    stream moves and a training run that computes this each epoch stays bit-identical); a branch
    ends at the env's termination rule or a non-finite prediction. Returns the mean discounted sum
    of the mean rewards (``model_return``), of the rewards less ``penalty_coef`` times the run's
    uncertainty penalty (``penalty_source`` and ``penalty_kind`` as in `uncertainty_penalty`;
    ``model_return_penalized``: the objective MOPO maximises, a lower bound under its assumptions)
    and the mean penalty along the way. Selecting runs or epochs on these
    uses no real-environment return, unlike selecting on evaluation returns (optimistic offline).
    """
    from focus_rs.world_models.ensemble import uncertainty_penalty

    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    obs = np.array(start_observations, dtype=np.float32)  # a copy: the rollout overwrites it
    if obs.ndim != 2 or obs.shape[1] != model.obs_dim or obs.shape[0] < 1:
        raise ValueError(f"start_observations must be (N >= 1, {model.obs_dim}), got {obs.shape}")
    model.eval()
    n = obs.shape[0]
    alive = np.ones(n, dtype=bool)
    plain, penalised = np.zeros(n), np.zeros(n)
    penalty_sum, penalty_rows = 0.0, 0
    for h in range(horizon):
        rows = np.flatnonzero(alive)
        act = np.asarray(act_fn(obs[rows]), dtype=np.float32).reshape(len(rows), model.act_dim)
        mean, logvar = model(torch.from_numpy(obs[rows]), torch.from_numpy(act), model.elites)
        avg = mean.mean(0).cpu().numpy()
        std = torch.exp(0.5 * logvar)
        penalty = uncertainty_penalty(std, model.obs_dim, penalty_source, penalty_kind, mean).cpu().numpy()
        next_obs = obs[rows] + avg[:, : model.obs_dim]
        reward = avg[:, -1]
        finite = np.isfinite(next_obs).all(axis=1) & np.isfinite(reward) & np.isfinite(penalty)
        discount = gamma**h
        plain[rows[finite]] += discount * reward[finite]
        penalised[rows[finite]] += discount * (reward[finite] - penalty_coef * penalty[finite])
        penalty_sum, penalty_rows = penalty_sum + float(penalty[finite].sum()), penalty_rows + int(finite.sum())
        done = np.asarray(termination(obs[rows], act, next_obs), dtype=bool)
        obs[rows[finite]] = next_obs[finite]
        alive[rows[~finite | done]] = False
        if not alive.any():
            break
    return {
        "model_return": float(plain.mean()),
        "model_return_penalized": float(penalised.mean()),
        "model_penalty_mean": penalty_sum / max(penalty_rows, 1),
    }


def true_next_observations(env_id: str, observations: Any, actions: Any) -> tuple[np.ndarray, np.ndarray]:
    """The environment's noise-free next observations and rewards for (observations, actions).

    Known for the shipped car (its dynamics with the noise set to zero) and for
    InvertedPendulum-v5 (MuJoCo set to each observation, one env step; deterministic).
    """
    from focus_rs.envs import resolve_env_id

    env_id = resolve_env_id(env_id)
    obs = np.asarray(observations, dtype=np.float64)
    act = np.asarray(actions, dtype=np.float64)
    if env_id == "focus_rs/CarDriving-v0":
        from focus_rs.envs.car_driving import reward, transition_mean

        nxt = transition_mean(obs, act)
        return nxt, reward(obs, nxt)
    if env_id == "InvertedPendulum-v5":
        import gymnasium

        env = gymnasium.make(env_id)
        try:
            env.reset(seed=0)
            # A MujocoEnv; gymnasium types `unwrapped` as a plain Env, without `set_state`.
            base: Any = env.unwrapped
            nxt = np.zeros_like(obs)
            rew = np.zeros(obs.shape[0])
            for i in range(obs.shape[0]):
                base.set_state(obs[i, :2], obs[i, 2:])
                nxt[i], rew[i], *_ = base.step(act[i])
            return nxt, rew
        finally:
            env.close()
    raise ValueError(f"no noise-free dynamics known for env {env_id!r}")


def model_error_along_rollouts(model: EnsembleDynamics, trace: RolloutTrace, env_id: str) -> dict[str, Any]:
    """Per rollout step: MSE of the model's mean next state (over elites) and reward against the env's.

    Step 0 rows start from dataset states; later steps are on states the model itself produced
    under the policy, which is where a model that generalises better should be more accurate.
    """
    if trace.step.size == 0:
        raise ValueError("the rollout trace is empty")
    true_next, true_reward = true_next_observations(env_id, trace.observations, trace.actions)
    mean, _ = _member_outputs(model, *_rows(model, trace.observations, trace.actions))
    avg = mean.mean(0).numpy().astype(np.float64)
    state_err = ((trace.observations + avg[:, : model.obs_dim] - true_next) ** 2).mean(axis=1)
    reward_err = (avg[:, -1] - true_reward) ** 2
    steps = int(trace.step.max()) + 1
    counts = np.bincount(trace.step, minlength=steps)

    def per_step(values: np.ndarray) -> list[float]:
        sums = np.bincount(trace.step, weights=values, minlength=steps)
        return [float(v) for v in sums / np.maximum(counts, 1)]

    return {
        "state_mse_per_step": per_step(state_err),
        "reward_mse_per_step": per_step(reward_err),
        "rows_per_step": [int(c) for c in counts],
        "state_mse": float(state_err.mean()),
        "reward_mse": float(reward_err.mean()),
    }


def value_overestimation(agent: SACAgent, env: Any, episodes: int = 5, seed: int = 0) -> dict[str, float]:
    """The critic's value against the discounted return the policy really gets, on real states.

    Runs ``episodes`` deterministic episodes in the real ``env`` (reset seeds ``seed``, ``seed + 1``,
    ...); at every visited state compares min(Q1, Q2)(s, pi(s)) with the discounted return from
    there on (the agent's gamma; the tail after a time limit is missing, so late states read low).
    A positive gap means the model rollouts taught the critic more value than the real env gives.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    gamma = agent.config.gamma
    q_values, returns = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=int(seed) + episode)
        states, rewards, done = [], [], False
        while not done:
            states.append(np.asarray(obs, dtype=np.float32))
            obs, reward, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            rewards.append(float(reward))
            done = bool(terminated or truncated)
        discounted = np.zeros(len(rewards))
        running = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            running = rewards[t] + gamma * running
            discounted[t] = running
        with torch.inference_mode():
            obs_t = torch.as_tensor(np.stack(states), device=agent.device)
            action = torch.as_tensor(
                agent.act(np.stack(states), deterministic=True), dtype=torch.float32, device=agent.device
            )
            q1, q2 = agent.critic(obs_t, action)
            q_values.append(torch.min(q1, q2).cpu().numpy().astype(np.float64))
        returns.append(discounted)
    q, g = np.concatenate(q_values), np.concatenate(returns)
    return {
        "q_mean": float(q.mean()),
        "discounted_return_mean": float(g.mean()),
        "overestimation_mean": float((q - g).mean()),
        "q_initial_mean": float(np.mean([v[0] for v in q_values])),
        "discounted_return_initial_mean": float(np.mean([r[0] for r in returns])),
        "states": float(q.size),
    }


@dataclass
class SavedRun:
    """What `load_run` reads from a run directory."""

    model: EnsembleDynamics
    agent: SACAgent
    env_id: str
    dataset: str
    rollout_horizon: int
    penalty_coef: float
    config: dict[str, Any]


def load_run(run_dir: str | Path, device: str = "cpu") -> SavedRun:
    """The world model (``world_model/``), the final policy and the resolved settings of a run.

    The policy is ``policy.pt`` when it holds an agent state, otherwise the agent of
    ``checkpoints/last.pt`` (both read with the weights-only checkpoint loader).
    """
    from focus_rs.utils.checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    resolved_path = run_dir / "resolved.json"
    if not resolved_path.is_file():
        raise FileNotFoundError(f"{resolved_path} not found; is {run_dir} a focus-rs train run directory?")
    resolved = json.loads(resolved_path.read_text())
    model = EnsembleDynamics.load(run_dir / "world_model", device=device)
    state = None
    policy_path, last_path = run_dir / "policy.pt", run_dir / "checkpoints" / "last.pt"
    if policy_path.is_file():
        loaded = load_checkpoint(policy_path)
        if all(key in loaded for key in _AGENT_KEYS):
            state = loaded
    if state is None and last_path.is_file():
        state = load_checkpoint(last_path, ("agent",))["agent"]
    if state is None:
        raise FileNotFoundError(f"{run_dir} has neither an agent state in {policy_path.name} nor {last_path}")
    agent = SACAgent.from_state_dict(state, device=device)
    mopo = resolved["config"]["mopo"]
    return SavedRun(
        model=model,
        agent=agent,
        env_id=str(resolved["env_id"]),
        dataset=str(resolved["config"]["dataset"]),
        rollout_horizon=int(mopo["rollout_horizon"]),
        penalty_coef=float(mopo["penalty_coef"]),
        config=resolved["config"],
    )


def _rows(model: EnsembleDynamics, observations: Any, actions: Any) -> tuple[torch.Tensor, torch.Tensor]:
    obs = np.asarray(observations, dtype=np.float32)
    act = np.asarray(actions, dtype=np.float32)
    if act.ndim == 1:
        act = act[:, None]
    if obs.ndim != 2 or obs.shape[1] != model.obs_dim:
        raise ValueError(f"observations must be (N, {model.obs_dim}), got {obs.shape}")
    if act.shape != (obs.shape[0], model.act_dim):
        raise ValueError(f"actions must be ({obs.shape[0]}, {model.act_dim}), got {act.shape}")
    return torch.from_numpy(obs).to(model.device), torch.from_numpy(act).to(model.device)


@torch.inference_mode()
def _member_outputs(model: EnsembleDynamics, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Elite means and log-variances (n_elites, B, n_s + 1) on the CPU, in chunks of 8192 rows."""
    model.eval()
    means, logvars = [], []
    for start in range(0, obs.shape[0], 8192):
        mean, logvar = model(obs[start : start + 8192], act[start : start + 8192], model.elites)
        means.append(mean.cpu())
        logvars.append(logvar.cpu())
    return torch.cat(means, dim=1), torch.cat(logvars, dim=1)


__all__ = [
    "PenaltyBreakdown",
    "RolloutTrace",
    "SavedRun",
    "breakdown_from_std",
    "compare_penalties",
    "load_run",
    "model_based_return",
    "model_error_along_rollouts",
    "penalty_breakdown",
    "policy_rollouts",
    "selection_start_rows",
    "true_next_observations",
    "value_overestimation",
]
