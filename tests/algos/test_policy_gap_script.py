"""scripts/diagnostics/policy_gap.py on tiny runs it makes itself: one seed, MOPO's all-ones mask
and the car's true mask, each policy measured in the real env and in both runs' models; and
scripts/diagnostics/early_stop_penalty.py, which refits one of those runs' world models."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the rl extra (torch), which scripts/test.sh installs")

from focus_rs.data import TransitionDataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "diagnostics" / "policy_gap.py"


def load_script(path=SCRIPT):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    import focus_rs
    from focus_rs.data import make_dataset, save_dataset
    from focus_rs.envs import true_mask

    ds = make_dataset("car", "random", size=1500, seed=0)
    root = tmp_path_factory.mktemp("runs")
    path = root / "car.npz"
    save_dataset(ds, str(path))
    small = {
        "world_model": {"max_gradient_steps": 5},
        "mopo": {"epochs": 2, "steps_per_epoch": 20, "rollout_freq": 20, "rollout_batch_size": 100, "eval_episodes": 1},
    }
    runs = []
    for name, extra in (
        ("mopo", {"algo": "mopo"}),
        ("true-mask", {"algo": "focus", "structure": {"mask": true_mask("car").astype(int).tolist()}}),
    ):
        out = root / name
        focus_rs.train(dataset=ds, seed=3, out=str(out), progress=False, **small, **extra)
        resolved = json.loads((out / "resolved.json").read_text())
        resolved["config"]["dataset"] = str(path)  # an in-memory dataset has no id to reload by
        (out / "resolved.json").write_text(json.dumps(resolved))
        runs.append(out)
    return runs


def test_the_script_measures_each_run_and_compares_a_seeds_models_on_the_same_states(tiny_runs, tmp_path):
    module = load_script()
    report_path = tmp_path / "gap.json"
    argv = [str(r) for r in tiny_runs] + ["--episodes", "2", "--steps", "3", "--json", str(report_path)]
    assert module.main(argv) == 0
    report = json.loads(report_path.read_text())
    mopo, masked = report["runs"]
    for run, other in ((mopo, masked), (masked, mopo)):
        assert run["curve"]["epochs"] == 2 and len(run["curve"]["q_mean"]) == 2
        assert len(run["model_error"]["episodes"]["state_mse_per_step"]) == 3
        assert len(run["model_error"]["dataset"]["state_mse_per_step"]) == 3
        # The same seed: the other run's model is evaluated on this run's real states.
        assert list(run["penalty"]["group_on_these_states"]) == [other["run"]]
        assert list(run["model_error"]["episodes_in_group_models"]) == [other["run"]]
        assert run["value"]["states"] == pytest.approx(2 * run["episodes"]["length_mean"])
        # The recomputed holdout split reproduces the fit report's per-member validation MSE.
        assert run["holdout_split"]["matches_fit_report"] and run["holdout_split"]["holdout_rows"] == 300
        assert set(run["heading_probe"]) == {"-4pi", "-2pi", "0", "+2pi", "+4pi"}
    # The heading probe uses the same dataset rows in both runs, so a model scores the same in each.
    for shift in ("0", "+2pi"):
        assert mopo["heading_probe"][shift][masked["run"]] == masked["heading_probe"][shift][masked["run"]]
    # A mask changes the state heads' penalty on the same states, not every number alike.
    own, cross = mopo["penalty"]["own"], mopo["penalty"]["group_on_these_states"][masked["run"]]
    assert own["rows"] == cross["rows"] and own["penalty_state_mean"] != cross["penalty_state_mean"]
    assert "agreement_with_final_normalized_return" not in report["summary"]  # two runs are too few


def test_open_loop_error_matches_the_models_own_mean_prediction(tiny_runs):
    from focus_rs.algos.diagnostics import load_run, true_next_observations

    module = load_script()
    run = load_run(tiny_runs[1])
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 6))
    act = rng.uniform(-1, 1, (64, 2, 1))
    err = module.open_loop_error(run.model, run.env_id, obs, act)
    first = run.model.predict(obs.astype(np.float32), act[:, 0].astype(np.float32))
    true1, reward1 = true_next_observations(run.env_id, obs, act[:, 0])
    np.testing.assert_allclose(err["state_mse_per_step"][0], ((first.next_obs_mean - true1) ** 2).mean(), rtol=1e-4)
    np.testing.assert_allclose(err["reward_bias_step1"], (first.reward_mean - reward1).mean(), rtol=1e-4, atol=1e-6)
    # Step 2 chains the model's own prediction, not the env's state.
    second = run.model.predict(first.next_obs_mean, act[:, 1].astype(np.float32))
    true2, _ = true_next_observations(run.env_id, true1, act[:, 1])
    np.testing.assert_allclose(err["state_mse_per_step"][1], ((second.next_obs_mean - true2) ** 2).mean(), rtol=1e-3)


def test_dataset_segments_stay_inside_one_episode():
    module = load_script()
    n = 8
    obs = np.arange(n * 6, dtype=np.float32).reshape(n, 6)
    nxt = np.roll(obs, -1, axis=0)
    timeouts = np.zeros(n, bool)
    timeouts[3] = True  # episode 0 is rows 0-3, episode 1 rows 4-7
    nxt[3] = obs[3] + 0.5
    nxt[7] = obs[7] + 0.5
    timeouts[7] = True
    terminals = np.zeros(n, bool)
    data = TransitionDataset(
        obs, np.zeros((n, 1), np.float32), np.zeros(n, np.float32), nxt, terminals, timeouts, {"env_id": "x"}
    )
    starts, acts = module.dataset_segments(data, 3, 100)
    # Three consecutive transitions of one episode start at rows 0, 1 (episode 0) and 4, 5 (episode 1).
    np.testing.assert_array_equal(starts, obs[[0, 1, 4, 5]])
    assert acts.shape == (4, 3, 1)
    with pytest.raises(ValueError, match="5 consecutive"):
        module.dataset_segments(data, 5, 100)


def test_a_directory_that_is_not_a_finished_run_is_refused_by_name(tmp_path, capsys):
    module = load_script()
    assert module.main([str(tmp_path)]) == 2
    assert str(tmp_path) in capsys.readouterr().err


def test_the_early_stop_script_reproduces_the_runs_fit_and_refits_with_a_fixed_step_count(tiny_runs, tmp_path):
    module = load_script(ROOT / "scripts" / "diagnostics" / "early_stop_penalty.py")
    report_path = tmp_path / "early_stop.json"
    assert module.main([str(tiny_runs[1]), "--steps", "10", "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["refit_reproduces_saved_model"] is True
    # The tiny runs cap the fit at 5 steps (one epoch of 1200 training rows in batches of 256).
    assert report["as_run"]["gradient_steps"] == 5 and report["fixed_steps"]["gradient_steps"] == 10
    assert report["fixed_steps"]["epochs"] == 2
    for fit in (report["as_run"], report["fixed_steps"]):
        assert 0.0 <= fit["reward_logvar_at_bound_fraction"] <= 1.0
        assert fit["penalty_on_dataset"] >= fit["penalty_reward_on_dataset"] > 0
    assert module.main([str(tmp_path), "--steps", "10"]) == 2
