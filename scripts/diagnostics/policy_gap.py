"""Why a run's policy is worse than its world model suggests: a side-by-side of finished runs.

For every run directory given (``focus-rs train --out RUN``, or an experiment's cells), with one
torch thread and fixed seeds, nothing trained:

* ``curve``: the learning curve from ``metrics.csv`` (peak, when it was first reached, the final
  epoch, the critic's mean Q per epoch): a late drop or never learned.
* ``episodes``: the final policy in the real env (deterministic, reset seeds ``seed``, ``seed +
  1``, ...; with ``--final-eval`` the resets of the run's own last evaluation instead, so the
  episodes are those behind its recorded final score, which the replay checks): returns,
  arrivals and, for the car, where it ends and how far its heading winds.
* ``model_error``: the run's world model against the env's noise-free dynamics, one step and
  ``--steps`` steps open loop (the trajectory's own actions), on the episodes' states and on
  dataset trajectories; and how far the episodes' states lie from the data.
* ``penalty``: MOPO's penalty (state heads, reward head) of every model of the same dataset and
  seed on the SAME episode states, and on dataset states.
* ``value``: the critics' Q on the episodes' states against the discounted real return.
* ``rollouts``: the policy's rollouts in its own model as MOPO makes them (horizon H):
  terminations, and model rewards above the arrival bonus threshold with no termination.
* ``criterion``: `model_based_return` (plain and penalised) of the final policy, its model-based
  return in every other model of its group, and the world model's elite validation error; the
  rank agreement of each with the real final return across the runs (Spearman, Kendall).

Usage:
    python scripts/diagnostics/policy_gap.py /tmp/exp/runs/table2/*car-medium-replay* \
        --episodes 10 --seed 0 --json policy_gap.json
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import stats
from scipy.spatial import cKDTree

from focus_rs.algos.diagnostics import (
    SavedRun,
    load_run,
    model_based_return,
    penalty_breakdown,
    policy_rollouts,
    selection_start_rows,
    true_next_observations,
    value_overestimation,
)
from focus_rs.algos.mopo import median_data_penalty
from focus_rs.data import TransitionDataset, load_dataset
from focus_rs.envs import make_env, termination_fn
from focus_rs.utils.seeding import derive_seed, spawn_seeds
from focus_rs.utils.threads import pinned_torch_threads
from focus_rs.world_models import EnsembleDynamics, holdout_strata, split_holdout

CAR = "focus_rs/CarDriving-v0"
# A car reward above this is the arrival bonus (50) less at most a step's progress term.
BONUS_THRESHOLD = 25.0
DATASET_ROWS = 1000


# ------------------------------------------------------------------------------------------------
# (a) the learning curve
def learning_curve(run_dir: Path) -> dict[str, Any]:
    """Per-epoch normalised return and mean Q, with the peak and where the run ends."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found; is {run_dir} a finished focus-rs train run?")
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} has no epoch rows")

    def column(name: str) -> list[float]:
        return [float(r[name]) for r in rows] if name in rows[0] else []

    score = column("eval_normalized_mean")
    peak = int(np.argmax(score))
    first_near_peak = next(i for i, s in enumerate(score) if s >= score[peak] - 5.0)
    return {
        "normalized": score,
        "q_mean": column("q_mean"),
        "rollout_penalty_mean": column("rollout_penalty_mean"),
        "peak": score[peak],
        "peak_epoch": peak + 1,
        "first_epoch_within_5_of_peak": first_near_peak + 1,
        "final": score[-1],
        "last5_mean": float(np.mean(score[-5:])),
        "epochs": len(score),
    }


# ------------------------------------------------------------------------------------------------
# (b), (e) the policy in the real env
def final_evaluation_resets(run: SavedRun) -> list[int]:
    """The env reset seeds of the run's last evaluation, drawn as the MOPO loop draws them: the
    epoch's seed ``derive_seed(seed, "eval", epochs - 1)``, then one per episode as
    `evaluate_policy` spawns them."""
    mopo = run.config["mopo"]
    epoch_seed = derive_seed(int(run.config["seed"]), "eval", int(mopo["epochs"]) - 1)
    return spawn_seeds(epoch_seed, int(mopo["eval_episodes"]), "evaluate_policy")


def replayed_final_evaluation(run_dir: Path, eps: list[dict[str, Any]], resets: list[int]) -> dict[str, Any]:
    """The replayed final evaluation against the last row of ``metrics.csv``: the same episodes
    give the same mean return, so a mismatch says the replay is not the run's evaluation."""
    with (run_dir / "metrics.csv").open(newline="") as f:
        recorded = float(list(csv.DictReader(f))[-1]["eval_return_mean"])
    replayed = float(np.mean([e["rewards"].sum() for e in eps]))
    return {
        "reset_seeds": resets,
        "return_mean": replayed,
        "recorded_return_mean": recorded,
        "reproduces_recorded": bool(np.isclose(replayed, recorded, rtol=1e-9, atol=1e-9)),
    }


def real_episodes(run: SavedRun, resets: list[int]) -> list[dict[str, Any]]:
    """Deterministic episodes of the final policy, one per reset seed: states (T + 1, n_s),
    actions, rewards, arrival."""
    env = make_env(run.env_id)
    out = []
    try:
        for reset in resets:
            obs, _ = env.reset(seed=reset)
            states, actions, rewards, terminated, done = [np.asarray(obs, np.float64)], [], [], False, False
            while not done:
                act = run.agent.act(np.asarray(obs, np.float32), deterministic=True)
                obs, reward, terminated, truncated, _ = env.step(act)
                states.append(np.asarray(obs, np.float64))
                actions.append(np.asarray(act, np.float64).reshape(-1))
                rewards.append(float(reward))
                done = bool(terminated or truncated)
            out.append(
                {
                    "states": np.stack(states),
                    "actions": np.stack(actions),
                    "rewards": np.asarray(rewards),
                    "terminated": bool(terminated),
                }
            )
    finally:
        env.close()
    return out


def behaviour(run: SavedRun, eps: list[dict[str, Any]], data: TransitionDataset) -> dict[str, Any]:
    returns = np.array([e["rewards"].sum() for e in eps])
    out: dict[str, Any] = {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "terminated_fraction": float(np.mean([e["terminated"] for e in eps])),
        "terminated": int(sum(e["terminated"] for e in eps)),
        "count": len(eps),
        "length_mean": float(np.mean([len(e["rewards"]) for e in eps])),
        "returns": returns.tolist(),
        "lengths": [len(e["rewards"]) for e in eps],
    }
    if run.env_id == CAR:
        from focus_rs.envs.car_driving import goal_distance

        final = np.stack([e["states"][-1] for e in eps])
        heading = np.concatenate([e["states"][:, 0] for e in eps])
        lo, hi = float(data.observations[:, 0].min()), float(data.observations[:, 0].max())
        out.update(
            {
                "final_position_mean": final[:, 4:6].mean(axis=0).tolist(),
                "final_position_std": final[:, 4:6].std(axis=0).tolist(),
                "final_goal_distance": goal_distance(final).tolist(),
                "heading_range": [float(heading.min()), float(heading.max())],
                "dataset_heading_range": [lo, hi],
                "heading_outside_dataset": float(((heading < lo) | (heading > hi)).mean()),
                "mean_speed": float(np.concatenate([e["states"][1:, 1] for e in eps]).mean()),
                # Arrival needs the next position within the goal radius: an episode that did not
                # arrive either never came near or passed the goal just outside it.
                "closest_goal_distance": [float(goal_distance(e["states"]).min()) for e in eps],
                "closest_goal_step": [int(np.argmin(goal_distance(e["states"]))) for e in eps],
                # Whether the heading left the data's range before or after the closest approach
                # tells a policy that winds and so misses from one that misses and then winds.
                "first_step_heading_outside_dataset": [
                    _first_true((e["states"][:, 0] < lo) | (e["states"][:, 0] > hi)) for e in eps
                ],
                "heading_range_per_episode": [
                    [float(e["states"][:, 0].min()), float(e["states"][:, 0].max())] for e in eps
                ],
            }
        )
    return out


@torch.inference_mode()
def episode_values(run: SavedRun, eps: list[dict[str, Any]]) -> dict[str, Any]:
    """The critic on each analysed episode's own states against the discounted return from there.

    Unlike `value_overestimation` (its own episodes from reset seeds 0, 1, ...) this reads the
    episodes above, so with ``--final-eval`` the critic is checked on the episodes behind the
    recorded score, split into those that ended (arrived) and those that ran to the time limit
    (whose tail after the limit is missing, so their return reads low).
    """
    gamma = run.agent.config.gamma
    q_start, g_start, gap = [], [], []
    for e in eps:
        rewards = e["rewards"]
        discounted = np.zeros(len(rewards))
        running = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            running = rewards[t] + gamma * running
            discounted[t] = running
        obs = np.asarray(e["states"][:-1], np.float32)
        act = torch.as_tensor(run.agent.act(obs, deterministic=True), dtype=torch.float32, device=run.agent.device)
        q1, q2 = run.agent.critic(torch.as_tensor(obs, device=run.agent.device), act)
        q = torch.min(q1, q2).cpu().numpy().astype(np.float64)
        q_start.append(float(q[0]))
        g_start.append(float(discounted[0]))
        gap.append(float((q - discounted).mean()))
    ended = np.array([e["terminated"] for e in eps])

    def part(select: np.ndarray) -> dict[str, float] | None:
        if not select.any():
            return None
        return {
            "episodes": int(select.sum()),
            "q_start_mean": float(np.mean(np.asarray(q_start)[select])),
            "discounted_return_start_mean": float(np.mean(np.asarray(g_start)[select])),
            "q_minus_return_mean": float(np.mean(np.asarray(gap)[select])),
        }

    return {"q_start": q_start, "discounted_return_start": g_start, "ended": part(ended), "not_ended": part(~ended)}


def _first_true(flags: np.ndarray) -> int | None:
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else None


def episode_rows(eps: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Every (state, action) an episode visited."""
    return (
        np.concatenate([e["states"][:-1] for e in eps]),
        np.concatenate([e["actions"] for e in eps]),
    )


# ------------------------------------------------------------------------------------------------
# (b) model error, one step and k steps open loop
@torch.inference_mode()
def open_loop_error(model: EnsembleDynamics, env_id: str, starts: np.ndarray, actions: np.ndarray) -> dict[str, Any]:
    """The elites' mean prediction chained over ``actions`` (N, k, n_a) against the env's noise-free one.

    Returns the state MSE (mean over dimensions and rows) after each step, the per-dimension MSE
    after one step and the first step's reward MSE and bias (model minus env: > 0 is optimism).
    """
    model.eval()
    pred = np.asarray(starts, np.float64).copy()
    true = pred.copy()
    state_mse, per_dim, reward_mse, reward_bias = [], None, None, None
    for h in range(actions.shape[1]):
        act = actions[:, h]
        mean, _ = model(
            torch.as_tensor(pred, dtype=torch.float32), torch.as_tensor(act, dtype=torch.float32), model.elites
        )
        avg = mean.mean(0).numpy().astype(np.float64)
        true_next, true_reward = true_next_observations(env_id, true, act)
        if h == 0:
            reward_mse = float(((avg[:, -1] - true_reward) ** 2).mean())
            reward_bias = float((avg[:, -1] - true_reward).mean())
        pred = pred + avg[:, : model.obs_dim]
        true = true_next
        squared = (pred - true) ** 2
        if h == 0:
            per_dim = squared.mean(axis=0).tolist()
        state_mse.append(float(squared.mean()))
    return {
        "state_mse_per_step": state_mse,
        "state_mse_step1_per_dim": per_dim,
        "reward_mse_step1": reward_mse,
        "reward_bias_step1": reward_bias,
    }


def episode_segments(eps: list[dict[str, Any]], k: int) -> tuple[np.ndarray, np.ndarray]:
    starts, acts = [], []
    for e in eps:
        for t in range(len(e["actions"]) - k + 1):
            starts.append(e["states"][t])
            acts.append(e["actions"][t : t + k])
    return np.asarray(starts), np.asarray(acts)


def dataset_segments(data: TransitionDataset, k: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``count`` evenly spaced starts of k consecutive dataset transitions of one episode."""
    obs, nxt = np.asarray(data.observations), np.asarray(data.next_observations)
    act = np.asarray(data.actions).reshape(len(obs), -1)
    ends = np.asarray(data.terminals, bool) | np.asarray(data.timeouts, bool)
    # Row i continues into row i + 1 when its next state is that row's state and it did not end.
    linked = np.zeros(len(obs), bool)
    linked[:-1] = np.all(nxt[:-1] == obs[1:], axis=1) & ~ends[:-1]
    valid = np.ones(len(obs) - k + 1, bool)
    for j in range(k - 1):
        valid &= linked[j : len(obs) - k + 1 + j]
    candidates = np.flatnonzero(valid)
    if candidates.size == 0:
        raise ValueError(f"the dataset has no {k} consecutive transitions of one episode")
    chosen = candidates[selection_start_rows(candidates.size, count)]
    return obs[chosen], np.stack([act[chosen + j] for j in range(k)], axis=1)


def coverage(states: np.ndarray, data: TransitionDataset) -> dict[str, float]:
    """How far visited states lie from the dataset, in the dataset's standardised units."""
    obs = np.asarray(data.observations, np.float64)
    mean, std = obs.mean(axis=0), np.maximum(obs.std(axis=0), 1e-12)
    tree = cKDTree((obs - mean) / std)
    visited, _ = tree.query((states - mean) / std, k=1)
    # Each dataset state's nearest other dataset state, for scale.
    within, _ = tree.query((obs - mean) / std, k=2)
    outside = ((states < obs.min(axis=0)) | (states > obs.max(axis=0))).any(axis=1)
    return {
        "nearest_data_distance_mean": float(visited.mean()),
        "nearest_data_distance_p90": float(np.quantile(visited, 0.9)),
        "dataset_nearest_neighbour_mean": float(within[:, 1].mean()),
        "outside_dataset_box": float(outside.mean()),
    }


@torch.inference_mode()
def disagreement(model: EnsembleDynamics, observations: np.ndarray, actions: np.ndarray) -> dict[str, float]:
    """The elites' disagreement: the norm over state outputs of the std across elites of their means.

    MOPO's penalty reads the stds each member predicts; disagreement reads how far the members'
    means differ, which need not stay flat where the data ends.
    """
    model.eval()
    mean, _ = model(
        torch.as_tensor(observations, dtype=torch.float32),
        torch.as_tensor(actions, dtype=torch.float32),
        model.elites,
    )
    spread = mean.std(dim=0, unbiased=False).numpy().astype(np.float64)
    return {
        "state_disagreement_mean": float(np.linalg.norm(spread[:, : model.obs_dim], axis=1).mean()),
        "reward_disagreement_mean": float(spread[:, -1].mean()),
    }


@torch.inference_mode()
def heading_probe(run: SavedRun, data: TransitionDataset, models: dict[str, EnsembleDynamics]) -> dict[str, Any]:
    """The car's dataset states with the heading d shifted by 0, +-2 pi and +-4 pi.

    The car's dynamics and reward are periodic in d, so a shifted state is the same physical
    state, but its d lies outside the data's range: each model's one-step error and penalty there
    (dataset actions) and the run's critic, min(Q1, Q2)(s, pi(s)), show what happens off the
    data along the one coordinate the policy can wind without bound.
    """
    rows = selection_start_rows(len(data.observations), DATASET_ROWS)
    base = np.asarray(data.observations, np.float64)[rows]
    act = np.asarray(data.actions, np.float64).reshape(len(data.observations), -1)[rows]
    out: dict[str, Any] = {}
    for name, turns in (("-4pi", -2), ("-2pi", -1), ("0", 0), ("+2pi", 1), ("+4pi", 2)):
        obs = base.copy()
        obs[:, 0] += 2 * np.pi * turns
        entry: dict[str, Any] = {"q_mean": _critic_value(run, obs)}
        for key, model in models.items():
            err = open_loop_error(model, run.env_id, obs, act[:, None])
            pen = penalty_breakdown(model, obs, act).summary()
            entry[key] = {
                "state_mse": err["state_mse_per_step"][0],
                "reward_bias": err["reward_bias_step1"],
                "penalty_total_mean": pen["penalty_total_mean"],
                "penalty_state_mean": pen["penalty_state_mean"],
            }
        out[name] = entry
    return out


@torch.inference_mode()
def goal_probe(run: SavedRun, distance: float = 1.0, speed: float = 0.4, count: int = 36) -> dict[str, float]:
    """The critic at ``count`` car states ``distance`` from the goal, driving away from it and toward it.

    The world model pays no arrival bonus (it predicts about the progress reward on the arrival
    transitions), so in the model rollouts arriving is only a termination: its worth over
    passing the goal is the value the critic gives the states just past it, driving away
    (``q_away_mean``; termination's value is 0). A critic that holds those states less
    negative gives the policy less reason to enter the goal radius rather than pass beside it.
    """
    from focus_rs.envs.car_driving import GOAL

    angles = np.linspace(-np.pi, np.pi, count, endpoint=False)
    out: dict[str, float] = {}
    for name, heading in (("away", angles), ("toward", np.angle(np.exp(1j * (angles + np.pi))))):
        obs = np.zeros((count, 6), np.float64)
        obs[:, 0] = heading
        obs[:, 1] = speed
        obs[:, 2], obs[:, 3] = speed * np.cos(heading), speed * np.sin(heading)
        obs[:, 4], obs[:, 5] = GOAL[0] + distance * np.cos(angles), GOAL[1] + distance * np.sin(angles)
        out[f"q_{name}_mean"] = _critic_value(run, obs)
    return out


# ------------------------------------------------------------------------------------------------
# (e) rollouts in the model as MOPO makes them
def model_rollouts(run: SavedRun, data: TransitionDataset, seed: int, starts: int) -> dict[str, Any]:
    obs = np.asarray(data.observations, np.float32)[selection_start_rows(len(data.observations), starts)]
    trace = policy_rollouts(run.agent, run.model, obs, run.rollout_horizon, termination_fn(run.env_id), seed=seed)
    summary = trace.summary()
    out = {
        "terminated_fraction": summary["terminated_fraction"],
        "termination_rate_per_step": summary["termination_rate_per_step"],
        "model_reward_mean": summary["model_reward_mean"],
        "penalty_total_mean": summary["penalty_total_mean"],
    }
    if run.env_id == CAR:
        bonus = trace.rewards > BONUS_THRESHOLD
        # The env pays the bonus only on arrival, which ends the episode; a bonus without a
        # termination is a reward the policy can collect again in the model.
        out["bonus_rewards_per_1000"] = float(1000 * bonus.mean())
        out["bonus_without_termination_per_1000"] = float(1000 * (bonus & ~trace.terminals).mean())
        lo, hi = float(data.observations[:, 0].min()), float(data.observations[:, 0].max())
        heading = trace.next_observations[:, 0]
        outside = (heading < lo) | (heading > hi)
        steps = int(trace.step.max()) + 1
        out["next_heading_outside_dataset_per_step"] = [float(outside[trace.step == h].mean()) for h in range(steps)]
    # What SAC bootstraps from: the critic at the rollouts' last next states against their starts.
    last = trace.step == trace.step.max()
    out["q_start_mean"] = _critic_value(run, obs)
    out["q_last_next_mean"] = _critic_value(run, trace.next_observations[last & ~trace.terminals])
    return out


@torch.inference_mode()
def _critic_value(run: SavedRun, observations: np.ndarray) -> float:
    """Mean of min(Q1, Q2)(s, pi(s)) with the deterministic policy (NaN for no rows)."""
    if len(observations) == 0:
        return float("nan")
    obs = np.asarray(observations, np.float32)
    act = torch.as_tensor(run.agent.act(obs, deterministic=True), dtype=torch.float32, device=run.agent.device)
    q1, q2 = run.agent.critic(torch.as_tensor(obs, device=run.agent.device), act)
    return float(torch.min(q1, q2).mean())


@torch.inference_mode()
def holdout_split(run: SavedRun, data: TransitionDataset, reported_mse: list[float]) -> dict[str, Any]:
    """Where the dataset's terminal transitions fell in the world model's holdout split.

    The split is drawn as `EnsembleDynamics.fit` draws it (`split_holdout` with the model's seed,
    ``min(N * holdout_ratio, max_holdout)`` rows held out, stratified when the model's config says
    so); every member's holdout MSE
    recomputed on these rows is checked against the fit report's, so a split that is not the
    fit's shows as ``matches_fit_report`` False instead of as a wrong count.
    """
    model, n = run.model, len(data.observations)
    holdout = min(int(n * model.config.holdout_ratio), model.config.max_holdout)
    strata = None
    if getattr(model.config, "holdout_split", "random") == "stratified":
        strata = holdout_strata(np.asarray(data.rewards), np.asarray(data.terminals))
    _, rows = split_holdout(n, holdout, model.seed, strata)
    obs = np.asarray(data.observations)[rows]
    act = np.asarray(data.actions).reshape(n, -1)[rows]
    targets = np.concatenate([np.asarray(data.next_observations)[rows] - obs, np.asarray(data.rewards)[rows, None]], 1)
    model.eval()
    mean, _ = model(torch.as_tensor(obs), torch.as_tensor(act))
    mse = ((mean.numpy().astype(np.float64) - targets) ** 2).mean(axis=(1, 2))
    terminals = np.asarray(data.terminals, bool)
    out: dict[str, Any] = {
        "holdout_rows": int(holdout),
        "terminals": int(terminals.sum()),
        "terminals_in_holdout": int(terminals[rows].sum()),
        "matches_fit_report": bool(np.allclose(mse, reported_mse, rtol=1e-3)),
    }
    _, logvar = model(
        torch.as_tensor(np.asarray(data.observations)),
        torch.as_tensor(np.asarray(data.actions).reshape(n, -1)),
        model.elites,
    )
    bound = float(model.max_logvar[-1])
    # Where the reward's log-variance sits at its learned upper bound the soft clamp is flat: the
    # head no longer adapts that row's variance, and the penalty there is the bound's.
    out["reward_max_logvar"] = bound
    out["reward_logvar_at_bound_fraction"] = float((logvar[..., -1].numpy() > bound - 0.05).mean())
    if terminals.any():
        # What the reward head makes of the terminal transitions: their reward, and its spread there.
        ends = np.flatnonzero(terminals)
        pred = model.predict(np.asarray(data.observations)[ends], np.asarray(data.actions).reshape(n, -1)[ends])
        out["terminal_reward_mean"] = float(np.asarray(data.rewards)[ends].mean())
        out["terminal_reward_predicted_mean"] = float(pred.reward_mean.mean())
        out["terminal_reward_std_mean"] = float(pred.member_std[:, :, -1].max(axis=0).mean())
    return out


# ------------------------------------------------------------------------------------------------
def analyse(
    run_dir: Path, run: SavedRun, data: TransitionDataset, episodes: int, seed: int, steps: int, final_eval: bool
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    resets = final_evaluation_resets(run) if final_eval else [seed + k for k in range(episodes)]
    eps = real_episodes(run, resets)
    visited_obs, visited_act = episode_rows(eps)
    ep_starts, ep_acts = episode_segments(eps, steps)
    ds_starts, ds_acts = dataset_segments(data, steps, DATASET_ROWS)
    env = make_env(run.env_id)
    try:
        value = value_overestimation(run.agent, env, episodes=episodes, seed=seed)
    finally:
        env.close()
    result = json.loads((run_dir / "result.json").read_text()) if (run_dir / "result.json").is_file() else {}
    fit = json.loads((run_dir / "fit_report.json").read_text())
    elite_mse = float(np.mean([fit["holdout_mse"][e] for e in fit["elites"]]))
    cell_file = run_dir / "experiment_cell.json"
    report = {
        "run": str(run_dir),
        # An experiment's cell name says the method (e.g. true-mask), which the config's algo does not.
        "cell": json.loads(cell_file.read_text())["cell"] if cell_file.is_file() else run_dir.name,
        # An experiment's run directories sit in a folder named after it; it tells apart the same
        # cell of two experiments (e.g. a remedy and the table it pairs with).
        "experiment": run_dir.resolve().parent.name,
        "algo": str(run.config["algo"]),
        "seed": int(run.config["seed"]),
        "dataset": run.dataset,
        "final_normalized_mean": result.get("final_normalized_mean"),
        "curve": learning_curve(run_dir),
        "episodes": behaviour(run, eps, data),
        "episode_values": episode_values(run, eps),
        **({"final_evaluation": replayed_final_evaluation(run_dir, eps, resets)} if final_eval else {}),
        "model_error": {
            "episodes": open_loop_error(run.model, run.env_id, ep_starts, ep_acts),
            "dataset": open_loop_error(run.model, run.env_id, ds_starts, ds_acts),
            "coverage": coverage(visited_obs, data),
        },
        "value": value,
        "rollouts": model_rollouts(run, data, seed, 2000),
        "elite_holdout_mse": elite_mse,
        "holdout_split": holdout_split(run, data, fit["holdout_mse"]),
        "fit_epochs": int(fit["epochs"]),
        "fit_gradient_steps": int(fit["gradient_steps"]),
    }
    return report, eps


def criterion(run: SavedRun, model: EnsembleDynamics, data: TransitionDataset) -> dict[str, float]:
    """`model_based_return` with the run's lambda, and with lambda in units of the model's median
    penalty on the data (``mopo.penalty_scale = "data_median"``), which compares across seeds."""
    starts = np.asarray(data.observations, np.float32)[selection_start_rows(len(data.observations))]
    source = str(run.config["mopo"].get("penalty_source", "all"))

    def returns(coef: float) -> dict[str, float]:
        act_fn = lambda obs: run.agent.act(obs, deterministic=True)  # noqa: E731
        return model_based_return(act_fn, model, starts, termination_fn(run.env_id), coef, source)

    actions = np.asarray(data.actions).reshape(len(data.observations), -1)
    median = median_data_penalty(model, data.observations, actions, model.obs_dim, source)
    out = returns(run.penalty_coef)
    out["penalty_data_median"] = median
    out["model_return_penalized_data_median"] = returns(run.penalty_coef / median)["model_return_penalized"]
    return out


def agreement(x: list[float], y: list[float]) -> dict[str, float]:
    rho, rho_p = stats.spearmanr(x, y)
    tau, tau_p = stats.kendalltau(x, y)
    return {"spearman": float(rho), "spearman_p": float(rho_p), "kendall": float(tau), "kendall_p": float(tau_p)}


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def cell_labels(reports: list[dict[str, Any]]) -> list[str]:
    """Each run's cell name, prefixed by its experiment where two runs share a cell name."""
    names = [r["cell"] for r in reports]
    return [f"{r['experiment']}/{r['cell']}" if names.count(r["cell"]) > 1 else r["cell"] for r in reports]


def markdown(reports: list[dict[str, Any]]) -> str:
    """Two tables: what each run's policy does and meets, and the selection criteria."""
    labels = cell_labels(reports)
    head = [
        "cell",
        "final (peak, epoch)",
        "critic Q, epoch 10 / 20 / last",
        "terminated (car: arrived)",
        "heading range",
        "model 1-step / k-step state MSE, policy's states",
        "same, dataset trajectories",
        "penalty, policy's states (state heads, reward head)",
        "penalty, dataset states",
        "elites' disagreement, policy's / dataset states",
        "Q - real discounted return",
        "rollouts' last heading out of data; Q there / at starts",
    ]
    lines = [_row(head), _row(["---"] * len(head))]
    for label, r in zip(labels, reports, strict=True):
        c, ep, me, pen, ro = r["curve"], r["episodes"], r["model_error"], r["penalty"], r["rollouts"]
        q = c["q_mean"]
        q_cells = " / ".join(f"{q[i]:.0f}" for i in (9, 19, -1)) if len(q) >= 20 else f"{q[-1]:.0f}" if q else "-"
        heading = ep.get("heading_range")
        out_last = ro.get("next_heading_outside_dataset_per_step", [float("nan")])[-1]
        lines.append(
            _row(
                [
                    label,
                    f"{c['final']:.1f} ({c['peak']:.1f}, {c['peak_epoch']})",
                    q_cells,
                    f"{ep['terminated']}/{ep['count']}",
                    f"{heading[0]:.1f}..{heading[1]:.1f}" if heading else "-",
                    f"{me['episodes']['state_mse_per_step'][0]:.2g} / {me['episodes']['state_mse_per_step'][-1]:.2g}",
                    f"{me['dataset']['state_mse_per_step'][0]:.2g} / {me['dataset']['state_mse_per_step'][-1]:.2g}",
                    f"{pen['own']['penalty_total_mean']:.3f} ({pen['own']['penalty_state_mean']:.3f}, "
                    f"{pen['own']['penalty_reward_mean']:.3f})",
                    f"{pen['own_on_dataset']['penalty_total_mean']:.3f}",
                    f"{pen['own_disagreement']['state_disagreement_mean']:.3f} / "
                    f"{pen['own_disagreement_on_dataset']['state_disagreement_mean']:.3f}",
                    f"{r['value']['overestimation_mean']:+.0f}",
                    f"{out_last:.2f}; {ro['q_last_next_mean']:.0f} / {ro['q_start_mean']:.0f}",
                ]
            )
        )
    crit_head = [
        "cell",
        "final",
        "model return",
        "penalised",
        "penalised, lambda / data median",
        "elite val. MSE",
        "terminals in holdout",
        "fit epochs (steps)",
    ]
    lines += ["", _row(crit_head), _row(["---"] * len(crit_head))]
    for label, r in zip(labels, reports, strict=True):
        k = r["criterion"]
        lines.append(
            _row(
                [
                    label,
                    f"{r['curve']['final']:.1f}",
                    f"{k['model_return']:.2f}",
                    f"{k['model_return_penalized']:.2f}",
                    f"{k['model_return_penalized_data_median']:.2f}",
                    f"{r['elite_holdout_mse']:.4g}",
                    f"{r['holdout_split']['terminals_in_holdout']} of {r['holdout_split']['terminals']}"
                    + ("" if r["holdout_split"]["matches_fit_report"] else " (split not the fit's)"),
                    f"{r['fit_epochs']} ({r['fit_gradient_steps']})",
                ]
            )
        )
    unreplayed = [
        label
        for label, r in zip(labels, reports, strict=True)
        if not r.get("final_evaluation", {}).get("reproduces_recorded", True)
    ]
    if unreplayed:
        lines += ["", "The replayed final evaluation does not give the recorded return for: " + ", ".join(unreplayed)]
    return "\n".join(lines)


def measure(
    dirs: list[Path], episodes: int, seed: int, steps: int, final_eval: bool = False
) -> list[dict[str, Any]] | None:
    """Every run's report (None, after an error line on stderr, when a directory is not a finished run)."""
    for d in dirs:
        if not (d / "resolved.json").is_file() or not (d / "fit_report.json").is_file():
            print(f"error: {d} is not a finished run directory (resolved.json, fit_report.json)", file=sys.stderr)
            return None
        # A run still training has its world model and a checkpoint but no final policy yet; its
        # checkpoint's agent is an unfinished policy, not the one the run reports.
        if not (d / "policy.pt").is_file():
            print(f"error: {d} has no policy.pt: the run has not finished training", file=sys.stderr)
            return None
    runs = {d: load_run(d) for d in dirs}
    datasets: dict[str, TransitionDataset] = {}
    for run in runs.values():
        if run.dataset not in datasets:
            datasets[run.dataset] = load_dataset(run.dataset)

    reports, visited, visited_eps = [], {}, {}
    for d, run in runs.items():
        data = datasets[run.dataset]
        report, eps = analyse(d, run, data, episodes, seed, steps, final_eval)
        reports.append(report)
        visited[d] = episode_rows(eps)
        visited_eps[d] = eps
        print(f"analysed {d}", file=sys.stderr)

    # (c) and the criterion: every model of a run's (dataset, seed) group on that run's states.
    for d, report in zip(dirs, reports, strict=True):
        run, data = runs[d], datasets[runs[d].dataset]
        group = [o for o in dirs if runs[o].dataset == run.dataset and runs[o].config["seed"] == run.config["seed"]]
        obs, act = visited[d]
        data_rows = selection_start_rows(len(data.observations), DATASET_ROWS)
        data_act = np.asarray(data.actions).reshape(len(data.observations), -1)[data_rows]
        report["penalty"] = {
            "own": penalty_breakdown(run.model, obs, act).summary(),
            "own_disagreement": disagreement(run.model, obs, act),
            "own_disagreement_on_dataset": disagreement(run.model, data.observations[data_rows], data_act),
            "own_on_dataset": penalty_breakdown(run.model, data.observations[data_rows], data_act).summary(),
            "group_on_these_states": {
                str(o): penalty_breakdown(runs[o].model, obs, act).summary() for o in group if o != d
            },
        }
        report["model_error"]["episodes_in_group_models"] = {
            str(o): open_loop_error(runs[o].model, run.env_id, *episode_segments(visited_eps[d], steps))
            for o in group
            if o != d
        }
        if run.env_id == CAR:
            report["heading_probe"] = heading_probe(run, data, {str(o): runs[o].model for o in group})
            report["goal_probe"] = goal_probe(run)
        report["criterion"] = criterion(run, run.model, data)
        report["criterion_in_group_models"] = {
            str(o): criterion(run, runs[o].model, data)["model_return"] for o in group if o != d
        }

    return reports


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("runs", nargs="+", help="finished run directories (resolved.json, world_model/, policy.pt)")
    parser.add_argument("--episodes", type=int, default=10, help="real-env episodes per run (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="first env reset seed; also seeds the model rollouts")
    parser.add_argument("--steps", type=int, default=5, help="open-loop steps of the k-step model error")
    parser.add_argument(
        "--final-eval",
        action="store_true",
        help="replay each run's own last evaluation (its reset seeds and episode count) instead of "
        "--episodes episodes from --seed; --episodes still sets the critic-versus-return episodes",
    )
    parser.add_argument("--json", default=None, help="also write the full report here")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.steps < 1:
        print("error: --episodes and --steps must be >= 1", file=sys.stderr)
        return 2
    # One torch thread, as the runs themselves use: the same floats on any machine.
    with pinned_torch_threads(1):
        reports = measure([Path(p) for p in args.runs], args.episodes, args.seed, args.steps, args.final_eval)
    if reports is None:
        return 2
    finals = [r["final_normalized_mean"] for r in reports]
    summary: dict[str, Any] = {"cells": len(reports)}
    if len(reports) >= 3 and all(f is not None for f in finals):
        summary["agreement_with_final_normalized_return"] = {
            "model_return": agreement([r["criterion"]["model_return"] for r in reports], finals),
            "model_return_penalized": agreement([r["criterion"]["model_return_penalized"] for r in reports], finals),
            "model_return_penalized_data_median": agreement(
                [r["criterion"]["model_return_penalized_data_median"] for r in reports], finals
            ),
            # Lower validation error should mean a better return: correlate its negative.
            "minus_elite_holdout_mse": agreement([-r["elite_holdout_mse"] for r in reports], finals),
        }
    out = {
        "episodes": args.episodes,
        "seed": args.seed,
        "steps": args.steps,
        "final_eval": args.final_eval,
        "summary": summary,
        "runs": reports,
    }
    text = json.dumps(out, indent=1)
    if args.json is not None:
        Path(args.json).write_text(text + "\n")
    print(markdown(reports))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
