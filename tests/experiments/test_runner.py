"""The runner on the shipped 2-cell tiny spec: result files, skip, resume, stale cells, Ray."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")

from focus_rs.experiments import load_spec, parse_spec, plan_cells, run_experiment
from focus_rs.experiments.results import VOLATILE_FIELDS, read_result, result_status, write_result
from focus_rs.experiments.worker import execute_cell

CELLS = ("focus__car-random-1000__s0", "mopo__car-random-1000__s0")


def stable(result: dict) -> dict:
    """A result without the fields that differ between machines, backends and resumptions."""
    return {k: v for k, v in result.items() if k not in (*VOLATILE_FIELDS, "resumed")}


def test_tiny_spec_writes_one_result_per_cell(tiny_run):
    from focus_rs.envs import true_mask
    from focus_rs.structure import structure_accuracy

    _, summary, folder = tiny_run
    assert sorted(summary.ran) == sorted(CELLS) and not summary.failed
    assert sorted(p.stem for p in folder.glob("*.json")) == sorted(CELLS)
    for cell in CELLS:
        result = read_result(folder / f"{cell}.json")
        assert (result["cell"], result["dataset"], result["seed"]) == (cell, "car-random-1000", 0)
        assert result["method"] == cell.split("__")[0]
        assert [p["epoch"] for p in result["curve"]] == [1, 2, 3]  # the spec's 3 epochs, raw and normalised
        low, high = result["references"]
        for point in result["curve"]:
            assert point["normalized_mean"] == pytest.approx(100 * (point["return_mean"] - low) / (high - low))
        assert result["final"]["return_mean"] == result["curve"][-1]["return_mean"]
        mask = np.array(result["mask"], dtype=bool)
        truth = true_mask("car")
        assert result["mask_accuracy"]["exact"] == pytest.approx(structure_accuracy(mask, truth))
        assert len(result["config_fingerprint"]) == 64 and result["code_version"]["package"]
        assert result["seconds"] > 0 and result["resumed"] is False
    mopo = read_result(folder / f"{CELLS[1]}.json")
    assert np.array(mopo["mask"]).all()  # MOPO: the all-ones mask
    run_dir = Path(mopo["run_dir"])
    assert run_dir.parts[-3:] == ("experiments", "tiny", CELLS[1]) and (run_dir / "checkpoints" / "last.pt").is_file()


def test_rerun_skips_fresh_cells(tiny_run, tiny_spec_path, monkeypatch):
    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    before = {p.name: p.read_bytes() for p in folder.glob("*.json")}
    summary = run_experiment(load_spec(tiny_spec_path), workers=2, log=lambda line: None)
    assert summary.ran == [] and sorted(summary.skipped) == sorted(CELLS)
    assert {p.name: p.read_bytes() for p in folder.glob("*.json")} == before


def test_stale_cells_are_detected_and_only_they_rerun(tiny_run, tiny_spec_path, tmp_path, monkeypatch):
    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    # A copy of the results, so the other tests keep theirs.
    results_root = tmp_path / "results"
    (results_root / "tiny").mkdir(parents=True)
    for p in folder.glob("*.json"):
        (results_root / "tiny" / p.name).write_bytes(p.read_bytes())
    focus_path, mopo_path = (results_root / "tiny" / f"{c}.json" for c in CELLS)
    fresh_mopo = read_result(mopo_path)

    settings = read_result(focus_path)
    settings["config_fingerprint"] = "0" * 64
    write_result(settings, focus_path)
    assert result_status(focus_path, fresh_mopo["config_fingerprint"])[0] == "stale"
    code = dict(fresh_mopo)
    code["code_version"] = {**code["code_version"], "source_hash": "f" * 64}
    write_result(code, mopo_path)
    status, why = result_status(mopo_path, fresh_mopo["config_fingerprint"])
    assert status == "stale" and "code changed" in why

    planned = {p.cell.cell_id: p for p in plan_cells(load_spec(tiny_spec_path), results_dir=results_root)}
    assert {c: planned[c].status for c in CELLS} == {CELLS[0]: "stale", CELLS[1]: "stale"}
    # With the MOPO result gone, --only-stale reruns the focus cell only and leaves MOPO missing.
    mopo_path.unlink()
    summary = run_experiment(
        load_spec(tiny_spec_path),
        workers=1,
        only_stale=True,
        results_dir=results_root,
        runs_dir=tmp_path / "runs",
        log=lambda line: None,
    )
    assert summary.ran == [CELLS[0]] and summary.skipped == [CELLS[1]]
    assert not mopo_path.exists()
    rerun = read_result(focus_path)
    assert rerun["config_fingerprint"] == planned[CELLS[0]].task.config_fingerprint
    assert stable(rerun) == stable(read_result(folder / f"{CELLS[0]}.json"))


class _Interrupt(KeyboardInterrupt):
    pass


def test_an_interrupted_cell_resumes_from_its_checkpoint(tiny_run, tiny_spec_path, tmp_path, monkeypatch):
    """Interrupt the MOPO cell after its first epoch (as a kill would), run it again: it resumes
    at epoch 2 and ends with the result of the uninterrupted run."""
    from focus_rs.algos.mopo import MOPOTrainer

    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    planned = {
        p.cell.cell_id: p
        for p in plan_cells(load_spec(tiny_spec_path), results_dir=tmp_path / "results", runs_dir=tmp_path / "runs")
    }
    task = planned[CELLS[1]].task
    original = MOPOTrainer.train_steps
    calls = {"n": 0}

    def interrupted(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise _Interrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(MOPOTrainer, "train_steps", interrupted)
    with pytest.raises(_Interrupt):
        execute_cell(task)
    run_dir = Path(task.run_dir)
    assert (run_dir / "checkpoints" / "last.pt").is_file() and not Path(task.result_path).exists()
    assert len((run_dir / "metrics.csv").read_text().strip().splitlines()) == 2  # header + epoch 1
    monkeypatch.setattr(MOPOTrainer, "train_steps", original)
    resumed = execute_cell(task)
    assert resumed["resumed"] is True
    assert stable(resumed) == stable(read_result(folder / f"{CELLS[1]}.json"))
    assert read_result(task.result_path) == resumed


def test_kill_9_of_the_runner_loses_at_most_the_current_epoch(tiny_spec_path, tmp_path):
    """SIGKILL the runner's process group once the MOPO cell has checkpointed an epoch: its worker
    dies with it, and the next run resumes with the finished epochs unchanged."""
    values = _tiny_values(tiny_spec_path)
    values["methods"] = ["mopo"]
    values["overrides"]["mopo"]["epochs"] = 8
    spec_path = tmp_path / "kill.toml"
    spec_path.write_text(_to_toml(values))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "focus_rs.cli", "experiment", "run", str(spec_path), "--workers", "1"]
    runner = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    run_dir = tmp_path / "runs" / "experiments" / "tiny" / CELLS[1]
    metrics = run_dir / "metrics.csv"
    checkpoint = run_dir / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 400
    while not checkpoint.is_file():
        assert runner.poll() is None, "the runner ended before its first epoch"
        assert time.monotonic() < deadline, "no epoch finished in time"
        time.sleep(0.05)
    os.kill(runner.pid, signal.SIGKILL)  # the runner only: its worker must die with it
    runner.wait()
    before = metrics.read_text().strip().splitlines()
    # The worker held the cell's lock; once it is dead the lock is free.
    lock = run_dir.parent / f".{run_dir.name}.lock"
    deadline = time.monotonic() + 30
    while True:
        with open(lock, "a+") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                assert time.monotonic() < deadline, "the worker outlived the killed runner"
                time.sleep(0.1)
    result_path = tmp_path / "results" / "tiny" / f"{CELLS[1]}.json"
    assert not result_path.exists()
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr
    result = read_result(result_path)
    assert result["resumed"] is True and len(result["curve"]) == 8
    after = metrics.read_text().strip().splitlines()
    assert 1 <= len(before) - 1 < 8
    # Every epoch finished before the kill has the same values after the resumption; only the
    # wall-clock column may differ, for an epoch whose checkpoint the kill cut short (recomputed).
    wall = before[0].split(",").index("wall_s")

    def values(line):
        return [v for i, v in enumerate(line.split(",")) if i != wall]

    assert [values(line) for line in after[: len(before)]] == [values(line) for line in before]


def _tiny_values(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text())


def _to_toml(values: dict) -> str:
    """A minimal TOML writer for the tiny spec's shapes (tables of scalars, lists, inline tables)."""

    def scalar(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines = [
        f"{k} = {scalar(v)}" for k, v in values.items() if not (isinstance(v, dict) and k in ("overrides", "method"))
    ]

    def table(prefix, d):
        flat = {k: v for k, v in d.items() if not isinstance(v, dict) or k == "options"}
        lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {scalar(v)}" for k, v in flat.items())
        for k, v in d.items():
            if isinstance(v, dict) and k != "options":
                table(f"{prefix}.{k}", v)

    for key in ("overrides", "method"):
        if key in values:
            table(key, values[key])
    return "\n".join(lines) + "\n"


def test_structure_cells_score_the_mask_against_the_truth(tiny_run, tmp_path, monkeypatch):
    workdir, _, _ = tiny_run
    monkeypatch.chdir(workdir)
    spec = parse_spec(
        {
            "name": "tiny-structure",
            "kind": "structure",
            "datasets": [{"path": "runs/experiments/datasets/car-random-1000.npz", "name": "car-random-1000"}],
            "methods": ["focus", "lncm"],
            "sizes": [150],
            "seeds": [0],
            "method": {
                "focus": {"options": {"kernel_width": "empirical"}},
                "lncm": {"lncm": {"warmup_steps": 20, "rounds": 4, "functional_steps": 5, "structural_steps": 2}},
            },
        }
    )
    summary = run_experiment(
        spec, workers=1, results_dir=tmp_path / "results", runs_dir=tmp_path / "runs", log=lambda line: None
    )
    assert not summary.failed, summary.failed
    from focus_rs.envs import true_mask
    from focus_rs.structure import structure_accuracy

    for cell in ("focus__car-random-1000__n150__s0", "lncm__car-random-1000__n150__s0"):
        result = read_result(tmp_path / "results" / "tiny-structure" / f"{cell}.json")
        assert result["kind"] == "structure" and result["size"] == 150
        mask = np.array(result["mask"], dtype=bool)
        assert mask.shape == (7, 6)
        assert result["mask_accuracy"]["exact"] == pytest.approx(structure_accuracy(mask, true_mask("car")))
    focus = read_result(tmp_path / "results" / "tiny-structure" / "focus__car-random-1000__n150__s0.json")
    assert np.array_equal(np.array(focus["pvalues"]) <= focus["threshold"], np.array(focus["mask"], dtype=bool))


def test_ray_backend_gives_the_local_result_files(tiny_run, tiny_spec_path, tmp_path, monkeypatch):
    try:
        import ray
    except ImportError:
        pytest.skip("ray is not importable (the `distributed` extra)")
    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = run_experiment(
            load_spec(tiny_spec_path),
            backend="ray",
            results_dir=tmp_path / "results",
            runs_dir=tmp_path / "runs",
            log=lambda line: None,
        )
    finally:
        ray.shutdown()
    assert sorted(summary.ran) == sorted(CELLS) and not summary.failed, summary.failed
    for cell in CELLS:
        on_ray = read_result(tmp_path / "results" / "tiny" / f"{cell}.json")
        local = read_result(folder / f"{cell}.json")
        assert stable(on_ray) == stable(local)
        assert set(on_ray) == set(local)


def test_the_command_line_runs_the_missing_cell_then_reports_both(
    tiny_run, tiny_spec_path, tmp_path, monkeypatch, capsys
):
    """`focus-rs experiment run` with every flag it passes on, then `report` on what it wrote."""
    from focus_rs.cli import main

    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)  # the spec's dataset path is relative to the current directory
    results, runs = tmp_path / "results", tmp_path / "runs"
    (results / "tiny").mkdir(parents=True)
    (results / "tiny" / f"{CELLS[0]}.json").write_bytes((folder / f"{CELLS[0]}.json").read_bytes())
    argv = ["experiment", "run", str(tiny_spec_path), "--workers", "1", "--results", str(results), "--runs", str(runs)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "running 1 on local with 1 worker(s)" in out and "tiny: 1 ran, 1 skipped, 0 failed" in out
    assert (runs / "tiny" / CELLS[1] / "checkpoints" / "last.pt").is_file()
    assert stable(read_result(results / "tiny" / f"{CELLS[1]}.json")) == stable(
        read_result(folder / f"{CELLS[1]}.json")
    )
    assert main(["experiment", "report", str(results / "tiny"), "--reps", "100", "--seed", "3"]) == 0
    assert "wrote " + str(results / "tiny" / "report" / "tiny.md") in capsys.readouterr().out
    text = (results / "tiny" / "report" / "tiny.md").read_text()
    assert "| car-random-1000 | focus | 1 (0) |" in text and "| car-random-1000 | mopo | 1 (0) |" in text

    # --only-stale leaves a missing cell missing.
    (results / "tiny" / f"{CELLS[0]}.json").unlink()
    assert main([*argv, "--only-stale"]) == 0
    assert "tiny: 0 ran, 2 skipped, 0 failed" in capsys.readouterr().out
    assert not (results / "tiny" / f"{CELLS[0]}.json").exists()


def test_a_failing_cell_is_reported_and_the_command_exits_1(tiny_run, tmp_path, monkeypatch, capsys):
    from focus_rs.cli import main

    workdir, _, _ = tiny_run
    monkeypatch.chdir(workdir)
    spec_path = tmp_path / "fail.toml"
    spec_path.write_text(
        'name = "fail"\nkind = "structure"\nmethods = ["focus"]\nsizes = [5000]\nseeds = [0]\n'
        'datasets = [{ path = "runs/experiments/datasets/car-random-1000.npz" }]\n'
    )
    results = tmp_path / "results"
    assert main(["experiment", "run", str(spec_path), "--results", str(results), "--runs", str(tmp_path / "r")]) == 1
    out = capsys.readouterr().out
    assert "focus__car-random-1000__n5000__s0: FAILED" in out and "has 1000 usable transitions" in out
    assert not (results / "fail").exists() or not any((results / "fail").glob("*.json"))
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\nmethods = ["focus"]\nseeds = [0]\ndatasets = ["x.npz"]\nworkers = 2\n')
    assert main(["experiment", "run", str(bad)]) == 2
    assert "bad.toml: workers: unknown field" in capsys.readouterr().err
