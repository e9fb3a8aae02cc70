"""The online loop: curve files, exact resume from a checkpoint, resume checks, the CLI."""

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch

from focus_rs.policies import SACConfig, SACTrainConfig, train_sac
from focus_rs.policies.training import run_sac

ENV_ID = "FocusRsTestPointMass-v0"


class PointMass(gym.Env):
    """x' = x + 0.3 a, reward -|x'|; fixed 10-step episodes (a cheap, seeded test env)."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.x = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1, 1))
        return np.array([self.x, 1.0]), {}

    def step(self, action):
        self.x += 0.3 * float(np.clip(action[0], -1, 1))
        return np.array([self.x, 1.0]), -abs(self.x), False, False, {}


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=PointMass, max_episode_steps=10)


def tiny_config(steps: int, **kw) -> SACTrainConfig:
    base = dict(
        env=ENV_ID,
        steps=steps,
        seed=3,
        eval_every=100,
        eval_episodes=2,
        start_steps=50,
        update_after=50,
        checkpoint_every=100,
        progress=False,
        sac=SACConfig(hidden_sizes=(32, 32), batch_size=32),
    )
    base.update(kw)
    return SACTrainConfig(**base)


def actor_params(result) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in result.agent.actor.parameters()])


def test_run_writes_curve_files_and_checkpoint(tmp_path):
    threads_before = torch.get_num_threads()
    result = train_sac(tiny_config(300, torch_threads=threads_before + 1), tmp_path)
    assert torch.get_num_threads() == threads_before  # pinned for the run only
    assert result.step == 300 and result.stopped_by == "steps"
    with open(tmp_path / "learning_curve.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in rows] == [100, 200, 300]
    assert all(np.isfinite(float(r["eval_return_mean"])) for r in rows)
    assert (tmp_path / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "checkpoint.pt").is_file()
    assert len(result.buffer) == 300 and result.agent.num_updates == 251


def test_resume_from_a_checkpoint_matches_an_uninterrupted_run(tmp_path):
    straight = run_sac(tiny_config(400), tmp_path / "straight")
    train_sac(tiny_config(200), tmp_path / "resumed")
    resumed = train_sac(tiny_config(400), tmp_path / "resumed", resume=True)
    assert torch.equal(actor_params(straight), actor_params(resumed))
    assert [r["eval_return_mean"] for r in straight.curve] == [r["eval_return_mean"] for r in resumed.curve]
    assert np.array_equal(
        straight.buffer.ordered_arrays()["observations"], resumed.buffer.ordered_arrays()["observations"]
    )


def test_same_seed_same_run(tmp_path):
    a = run_sac(tiny_config(150))
    b = run_sac(tiny_config(150))
    c = run_sac(tiny_config(150, seed=4))
    assert torch.equal(actor_params(a), actor_params(b))
    assert not torch.equal(actor_params(a), actor_params(c))


def test_resume_refuses_changed_settings_and_missing_checkpoints(tmp_path):
    train_sac(tiny_config(100), tmp_path)
    with pytest.raises(ValueError, match=r"settings \['seed'\] differ"):
        train_sac(tiny_config(200, seed=9), tmp_path, resume=True)
    from focus_rs.utils.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="does not exist"):
        train_sac(tiny_config(200), tmp_path / "empty", resume=True)


def test_stop_when_stops_right_after_the_evaluation():
    result = run_sac(tiny_config(1000), stop_when=lambda row: row["step"] >= 200)
    assert result.stopped_by == "stop_when" and result.step == 200 and len(result.buffer) == 200


def test_config_validation():
    with pytest.raises(ValueError, match="eval_every"):
        tiny_config(100, eval_every=0)
    with pytest.raises(ValueError, match="stop_score needs reference returns"):
        tiny_config(100, stop_score=50.0)


def test_cli_sac_runs_and_resumes(tmp_path, capsys):
    from focus_rs.cli import main

    out = tmp_path / "run"
    args = [
        "sac",
        "--env",
        ENV_ID,
        "--steps",
        "120",
        "--seed",
        "1",
        "--out",
        str(out),
        "--eval-every",
        "60",
        "--eval-episodes",
        "1",
        "--start-steps",
        "40",
        "--update-after",
        "40",
        "--no-progress",
    ]
    assert main(args) == 0
    assert '"steps": 120' in capsys.readouterr().out
    assert main([*args[:4], "180", *args[5:], "--resume"]) == 0
    with open(out / "learning_curve.csv") as handle:
        assert [int(r["step"]) for r in csv.DictReader(handle)] == [60, 120, 180]


def test_evaluate_policy_is_seeded_and_accepts_one_or_two_argument_policies():
    from focus_rs.policies import evaluate_policy

    env = gym.make(ENV_ID)
    still = evaluate_policy(env, lambda obs: np.zeros(1), episodes=4, seed=0)
    again = evaluate_policy(env, lambda obs, deterministic: np.zeros(1), episodes=4, seed=0)
    other = evaluate_policy(env, lambda obs: np.zeros(1), episodes=4, seed=1)
    assert still.shape == (4,) and np.array_equal(still, again) and not np.array_equal(still, other)
    # Standing still at x earns -10|x|; steering to the origin does better on every episode.
    homing = evaluate_policy(env, lambda obs: np.clip(-obs[:1] / 0.3, -1, 1), episodes=4, seed=0)
    assert np.all(homing > still)
    with pytest.raises(ValueError, match="episodes must be > 0"):
        evaluate_policy(env, lambda obs: np.zeros(1), episodes=0, seed=0)
