"""scripts/diagnostics/policy_gap.py --final-eval on a tiny run it makes itself: the replayed episodes
are the run's own last evaluation (their mean return is the recorded one), a replay that does not
match is reported, two experiments' copies of one cell are told apart, and the goal probe reads the
critic where the policy passes beside the goal."""

import csv
import json
import shutil

import pytest

pytest.importorskip("torch", reason="needs the rl extra (torch), which scripts/test.sh installs")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A two-epoch MOPO run on a saved car dataset, in a folder named like an experiment's."""
    import focus_rs
    from focus_rs.data import make_dataset, save_dataset

    root = tmp_path_factory.mktemp("runs")
    save_dataset(make_dataset("car", "random", size=1500, seed=0), str(root / "car.npz"))
    tiny = {"epochs": 2, "steps_per_epoch": 20, "rollout_freq": 20, "rollout_batch_size": 100, "eval_episodes": 3}
    out = root / "table" / "mopo__car__s3"
    # Trained from the file's path, so resolved.json names a dataset the script can reload.
    focus_rs.train(
        dataset=str(root / "car.npz"),
        algo="mopo",
        seed=3,
        out=str(out),
        progress=False,
        world_model={"max_gradient_steps": 5},
        mopo=tiny,
    )
    return out


def test_final_eval_replays_the_runs_last_evaluation(tiny_run, tmp_path, diagnostic):
    module = diagnostic("policy_gap")
    report_path = tmp_path / "gap.json"
    argv = [str(tiny_run), "--final-eval", "--episodes", "1", "--steps", "2", "--json", str(report_path)]
    assert module.main(argv) == 0
    run = json.loads(report_path.read_text())["runs"][0]
    replay = run["final_evaluation"]
    with (tiny_run / "metrics.csv").open(newline="") as f:
        recorded = float(list(csv.DictReader(f))[-1]["eval_return_mean"])
    assert replay["reproduces_recorded"] is True and replay["return_mean"] == pytest.approx(recorded, rel=1e-9)
    # The run's eval_episodes (3), not --episodes (1), and not the resets 0, 1, 2.
    assert len(replay["reset_seeds"]) == 3 and replay["reset_seeds"] != [0, 1, 2]
    episodes = run["episodes"]
    assert episodes["count"] == 3 and len(episodes["returns"]) == 3
    for closest, step, length in zip(
        episodes["closest_goal_distance"], episodes["closest_goal_step"], episodes["lengths"], strict=True
    ):
        assert closest >= 0 and 0 <= step <= length
    assert len(episodes["first_step_heading_outside_dataset"]) == 3
    values = run["episode_values"]
    assert len(values["q_start"]) == 3
    split = [part["episodes"] for part in (values["ended"], values["not_ended"]) if part is not None]
    assert sum(split) == 3

    # Without --final-eval the episodes start from --seed, and no replay is claimed.
    assert module.main([str(tiny_run), "--episodes", "1", "--steps", "2", "--json", str(report_path)]) == 0
    plain = json.loads(report_path.read_text())["runs"][0]
    assert "final_evaluation" not in plain and plain["episodes"]["count"] == 1


def test_a_replay_that_misses_the_recorded_return_is_reported_and_experiments_are_told_apart(
    tiny_run, tmp_path, capsys, diagnostic
):
    module = diagnostic("policy_gap")
    # The same cell in two experiments' folders; the second one's recorded return is altered.
    copies = []
    for experiment in ("table", "remedy"):
        copy = tmp_path / experiment / tiny_run.name
        shutil.copytree(tiny_run, copy)
        copies.append(copy)
    metrics = copies[1] / "metrics.csv"
    with metrics.open(newline="") as f:
        rows = list(csv.DictReader(f))
    rows[-1]["eval_return_mean"] = str(float(rows[-1]["eval_return_mean"]) + 1.0)
    with metrics.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    report_path = tmp_path / "gap.json"
    argv = [str(c) for c in copies] + ["--final-eval", "--episodes", "1", "--steps", "2", "--json", str(report_path)]
    assert module.main(argv) == 0
    table, remedy = json.loads(report_path.read_text())["runs"]
    assert table["final_evaluation"]["reproduces_recorded"] is True
    assert remedy["final_evaluation"]["reproduces_recorded"] is False
    assert (table["experiment"], remedy["experiment"]) == ("table", "remedy")
    printed = capsys.readouterr().out
    assert f"| table/{tiny_run.name} |" in printed and f"| remedy/{tiny_run.name} |" in printed
    assert f"does not give the recorded return for: remedy/{tiny_run.name}" in printed


def test_the_goal_probe_reads_the_critic_just_past_the_goal_driving_away_and_toward_it(
    tiny_run, monkeypatch, diagnostic
):
    import numpy as np

    from focus_rs.algos.diagnostics import load_run
    from focus_rs.envs.car_driving import GOAL

    module = diagnostic("policy_gap")
    seen = []
    monkeypatch.setattr(module, "_critic_value", lambda run, obs: seen.append(np.array(obs)) or float(len(seen)))
    probe = module.goal_probe(load_run(tiny_run), distance=1.0, speed=0.4, count=12)
    assert probe == {"q_away_mean": 1.0, "q_toward_mean": 2.0}
    for obs, sign in zip(seen, (1.0, -1.0), strict=True):
        offset = obs[:, 4:6] - GOAL
        np.testing.assert_allclose(np.hypot(offset[:, 0], offset[:, 1]), 1.0)
        velocity = obs[:, 2:4]
        np.testing.assert_allclose(velocity, 0.4 * np.stack([np.cos(obs[:, 0]), np.sin(obs[:, 0])], 1))
        # Away: the velocity points along the offset from the goal; toward: against it.
        np.testing.assert_allclose((offset * velocity).sum(axis=1), sign * 0.4, atol=1e-12)
        assert np.all(np.abs(obs[:, 0]) <= np.pi)  # inside the data's heading range


def test_a_run_still_training_is_refused_by_name(tiny_run, tmp_path, capsys, diagnostic):
    module = diagnostic("policy_gap")
    # What a run directory holds mid-training: everything but the final policy.
    unfinished = tmp_path / "remedy" / tiny_run.name
    shutil.copytree(tiny_run, unfinished)
    (unfinished / "policy.pt").unlink()
    assert (unfinished / "checkpoints" / "last.pt").is_file()
    assert module.main([str(tiny_run), str(unfinished), "--episodes", "1"]) == 2
    assert f"{unfinished} has no policy.pt: the run has not finished training" in capsys.readouterr().err
