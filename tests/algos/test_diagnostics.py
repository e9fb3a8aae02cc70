"""focus_rs.algos.diagnostics: the penalty split by head, policy rollouts in the model, model error
along them, penalties of two models on the same states, and reading a saved run directory."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from focus_rs.algos.diagnostics import (
    breakdown_from_std,
    compare_penalties,
    load_run,
    model_based_return,
    model_error_along_rollouts,
    penalty_breakdown,
    policy_rollouts,
    selection_start_rows,
    true_next_observations,
)
from focus_rs.envs import termination_fn
from focus_rs.policies import SACAgent, SACConfig
from focus_rs.world_models import EnsembleDynamics, Prediction, WorldModelConfig

ROOT = Path(__file__).resolve().parents[2]
OBS_DIM, ACT_DIM = 6, 1


def tiny_model(seed=0, mask=None):
    cfg = WorldModelConfig(
        ensemble_size=3, num_elites=2, hidden_dims=(16,), weight_decays=(0.0, 0.0), per_output_hidden_dim=8
    )
    mask = np.ones((OBS_DIM + ACT_DIM, OBS_DIM), bool) if mask is None else mask
    return EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=mask, seed=seed)


def test_breakdown_splits_the_norm_into_state_and_reward_heads():
    std = np.zeros((2, 2, OBS_DIM + 1))
    std[0, 0, 0], std[0, 0, -1] = 3.0, 4.0  # member 0, row 0: norm 5, reward share 16/25
    std[1, 0, 1] = 1.0
    std[1, 1, 2] = 2.0  # row 1: state only
    b = breakdown_from_std(std, OBS_DIM)
    np.testing.assert_allclose(b.total, [5.0, 2.0])
    np.testing.assert_allclose(b.state, [3.0, 2.0])
    np.testing.assert_allclose(b.reward, [4.0, 0.0])
    np.testing.assert_allclose(b.reward_share, [16 / 25, 0.0])
    assert b.summary()["rows_mostly_reward"] == 0.5
    with pytest.raises(ValueError, match="obs_dim"):
        breakdown_from_std(std[:, :, :3], OBS_DIM)


def test_penalty_breakdown_total_is_the_penalty_mopo_uses():
    model = tiny_model()
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(300, OBS_DIM)), rng.uniform(-1, 1, (300, ACT_DIM))
    b = penalty_breakdown(model, obs, act)
    np.testing.assert_allclose(b.total, model.predict(obs, act).penalty, rtol=1e-5)
    assert np.all(b.state <= b.total + 1e-6) and np.all(b.reward <= b.total + 1e-6)
    other = tiny_model(seed=1)
    both = compare_penalties({"a": model, "b": other}, obs, act)
    np.testing.assert_array_equal(both["a"].total, b.total)
    assert not np.allclose(both["b"].total, b.total)
    with pytest.raises(ValueError, match="actions must be"):
        penalty_breakdown(model, obs, act[:10])


class DriftModel:
    """Moves p by +1 per step with fixed std (arrives at the goal from (4, 4) after two steps)."""

    obs_dim, act_dim = OBS_DIM, ACT_DIM

    def __init__(self):
        self.sample_generator = torch.Generator().manual_seed(0)

    def predict(self, obs, act):
        nxt = obs.copy()
        nxt[:, 4:6] += 1.0
        reward = np.ones(len(obs), np.float32)
        std = np.full((2, len(obs), OBS_DIM + 1), 0.1, np.float32)
        return Prediction(nxt, reward, nxt, reward, std, np.linalg.norm(std, axis=2).max(axis=0))


def test_policy_rollouts_record_terminations_per_step():
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(8, 8)), seed=0)
    starts = np.zeros((2, OBS_DIM), np.float32)
    starts[0, 4:6] = 4.0
    starts[1, 4:6] = -10.0
    trace = policy_rollouts(agent, DriftModel(), starts, horizon=3, termination=termination_fn("car"))
    np.testing.assert_array_equal(trace.step, [0, 0, 1, 1, 2])
    np.testing.assert_allclose(trace.termination_rates(), [0.0, 0.5, 0.0])
    summary = trace.summary()
    assert summary["terminated_fraction"] == 0.5 and summary["transitions"] == 5
    np.testing.assert_allclose(trace.penalty.total, np.sqrt(7) * 0.1, rtol=1e-6)


def test_rollouts_are_reproducible_and_model_error_is_measured_on_the_visited_states():
    model = tiny_model()
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(8, 8)), seed=0)
    starts = np.random.default_rng(1).normal(size=(40, OBS_DIM)).astype(np.float32)
    a = policy_rollouts(agent, model, starts, horizon=3, termination=termination_fn("car"), seed=7)
    b = policy_rollouts(agent, model, starts, horizon=3, termination=termination_fn("car"), seed=7)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.next_observations, b.next_observations)
    error = model_error_along_rollouts(model, a, "car")
    first = a.step == 0
    true_next, true_reward = true_next_observations("car", a.observations[first], a.actions[first])
    mean = model.predict(a.observations[first], a.actions[first]).next_obs_mean
    expected = float(((mean.astype(np.float64) - true_next) ** 2).mean(axis=1).mean())
    assert error["state_mse_per_step"][0] == pytest.approx(expected, rel=1e-4)
    assert error["rows_per_step"][0] == 40 and len(error["state_mse_per_step"]) == int(a.step.max()) + 1


def test_true_next_observations_of_the_shipped_envs():
    from focus_rs.envs import make_env
    from focus_rs.envs.car_driving import transition_mean

    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(5, OBS_DIM)), rng.uniform(-1, 1, (5, 1))
    nxt, rew = true_next_observations("car", obs, act)
    np.testing.assert_allclose(nxt, transition_mean(obs, act))
    env = make_env("pendulum")
    start, _ = env.reset(seed=3)
    stepped, reward, *_ = env.step(np.array([0.5]))
    nxt, rew = true_next_observations("pendulum", start[None], np.array([[0.5]]))
    np.testing.assert_allclose(nxt[0], stepped, atol=1e-9)
    assert rew[0] == reward
    with pytest.raises(ValueError):
        true_next_observations("CartPole-v1", obs, act)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    import focus_rs
    from focus_rs.data import make_dataset

    ds = make_dataset("car", "random", size=1500, seed=0)
    out = tmp_path_factory.mktemp("runs") / "mopo"
    focus_rs.train(
        algo="mopo",
        dataset=ds,
        seed=0,
        out=str(out),
        progress=False,
        world_model={"max_gradient_steps": 5},
        mopo={"epochs": 1, "steps_per_epoch": 20, "rollout_freq": 20, "rollout_batch_size": 100, "eval_episodes": 1},
    )
    path = out.parent / "car.npz"
    from focus_rs.data import save_dataset

    save_dataset(ds, str(path))
    resolved = json.loads((out / "resolved.json").read_text())
    resolved["config"]["dataset"] = str(path)  # an in-memory dataset has no id to reload by
    (out / "resolved.json").write_text(json.dumps(resolved))
    return out


def test_load_run_and_the_penalty_sources_script(tiny_run, tmp_path):
    run = load_run(tiny_run)
    assert run.env_id == "focus_rs/CarDriving-v0" and run.rollout_horizon == 5 and run.penalty_coef == 1.0
    assert run.agent.obs_dim == OBS_DIM and run.model.architecture == "per_output"
    report_path = tmp_path / "report.json"
    # The interpreter's own path: the focus_rs under test (installed, or a checkout with its core).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "diagnostics" / "penalty_sources.py"),
            str(tiny_run),
            "--compare",
            str(tiny_run),
            "--starts",
            "50",
            "--json",
            str(report_path),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(report_path.read_text())
    assert report["rollouts"]["rollouts"] == 50
    # The same model on the same states: the same penalty.
    assert report["compare"]["penalty_ratio_compare_over_run"] == pytest.approx(1.0)
    assert len(report["model_error_along_rollouts"]["state_mse_per_step"]) >= 1
    with pytest.raises(FileNotFoundError, match="resolved.json"):
        load_run(tmp_path)


def test_value_overestimation_compares_q_with_the_discounted_real_return():
    from focus_rs.algos.diagnostics import value_overestimation

    class ConstantEnv:
        """Three steps of reward 1, then a time limit."""

        def reset(self, seed=None):
            self.t = 0
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            self.t += 1
            return np.full(OBS_DIM, self.t, np.float32), 1.0, False, self.t >= 3, {}

    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(8, 8), gamma=0.5), seed=0)
    report = value_overestimation(agent, ConstantEnv(), episodes=2)
    # Discounted returns from the three states: 1.75, 1.5, 1.
    assert report["discounted_return_initial_mean"] == pytest.approx(1.75)
    assert report["discounted_return_mean"] == pytest.approx((1.75 + 1.5 + 1.0) / 3)
    assert report["states"] == 6
    assert report["overestimation_mean"] == pytest.approx(report["q_mean"] - report["discounted_return_mean"])


class MeanDriftModel(torch.nn.Module):
    """Mean prediction: p moves by +1 per step, reward 2, every std 0.1 (arrives from (4, 4) in two steps)."""

    obs_dim, act_dim = OBS_DIM, ACT_DIM

    def __init__(self):
        super().__init__()
        self.elites = torch.arange(2)

    def forward(self, obs, act, members):
        mean = torch.zeros(len(members), obs.shape[0], OBS_DIM + 1)
        mean[:, :, 4:6], mean[:, :, -1] = 1.0, 2.0
        return mean, torch.full_like(mean, 2 * np.log(0.1))


def test_model_based_return_sums_discounted_mean_rewards_less_the_penalty_until_termination():
    starts = np.zeros((2, OBS_DIM), np.float32)
    starts[0, 4:6] = 4.0  # arrives (terminates) on its second step
    starts[1, 4:6] = -100.0  # never arrives within the horizon
    kept = starts.copy()
    gamma, lam, horizon = 0.9, 3.0, 6
    result = model_based_return(
        lambda obs: np.zeros((len(obs), ACT_DIM)),
        MeanDriftModel(),
        starts,
        termination_fn("car"),
        lam,
        horizon=horizon,
        gamma=gamma,
    )
    discounts = gamma ** np.arange(horizon)
    penalty = np.sqrt(OBS_DIM + 1) * 0.1
    assert result["model_return"] == pytest.approx((2 * discounts[:2].sum() + 2 * discounts.sum()) / 2, rel=1e-6)
    assert result["model_return_penalized"] == pytest.approx(
        ((2 - lam * penalty) * discounts[:2].sum() + (2 - lam * penalty) * discounts.sum()) / 2, rel=1e-6
    )
    assert result["model_penalty_mean"] == pytest.approx(penalty, rel=1e-6)
    state_only = model_based_return(
        lambda obs: np.zeros((len(obs), ACT_DIM)),
        MeanDriftModel(),
        starts,
        termination_fn("car"),
        lam,
        penalty_source="state",
        horizon=horizon,
        gamma=gamma,
    )
    assert state_only["model_penalty_mean"] == pytest.approx(np.sqrt(OBS_DIM) * 0.1, rel=1e-6)
    np.testing.assert_array_equal(starts, kept)  # the caller's start states are not overwritten
    with pytest.raises(ValueError, match="start_observations"):
        model_based_return(lambda obs: obs, MeanDriftModel(), starts[:, :3], termination_fn("car"), lam)


def test_selection_start_rows_are_evenly_spaced_and_bounded():
    np.testing.assert_array_equal(selection_start_rows(5, 3), [0, 2, 4])
    np.testing.assert_array_equal(selection_start_rows(3, 10), [0, 1, 2])
    assert len(selection_start_rows(100_000)) == 1000


def test_the_criterion_is_in_every_metrics_row_and_leaves_training_bit_identical(monkeypatch):
    """The per-epoch model-based return draws no random numbers: a run without it trains the same
    policy and evaluates it to the same returns, to the bit."""
    import focus_rs
    from focus_rs.algos import diagnostics
    from focus_rs.data import make_dataset

    dataset = make_dataset("car", "random", size=1500, seed=0)

    def run():
        return focus_rs.train(
            algo="mopo",
            dataset=dataset,
            seed=1,
            out=None,
            preset="smoke",
            progress=False,
            world_model={"max_epochs": 2},
            mopo={"epochs": 2, "steps_per_epoch": 30, "rollout_freq": 15, "rollout_batch_size": 200},
        )

    with_criterion = run()
    with monkeypatch.context() as patch:
        patch.setattr(diagnostics, "model_based_return", lambda *args, **kwargs: {})
        without = run()
    keys = ("model_return", "model_return_penalized", "model_penalty_mean")
    assert all(np.isfinite(row[k]) for row in with_criterion.metrics for k in keys)
    assert all(not set(keys) & set(row) for row in without.metrics)
    shared = [{k: v for k, v in row.items() if k not in keys and k != "wall_s"} for row in with_criterion.metrics]
    assert shared == [{k: v for k, v in row.items() if k != "wall_s"} for row in without.metrics]
    a, b = with_criterion.policy.to_state()["actor"], without.policy.to_state()["actor"]
    assert all(torch.equal(a[k], b[k]) for k in a)
