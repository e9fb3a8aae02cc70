"""Training commands under SIGKILL: `focus-rs train` and `focus-rs sac` killed at a commit point (the
k-th rename of an atomic write) or at a random moment, then continued with `--resume`; `focus-rs
experiment run` killed at random moments, then rerun. Whatever the moment, the continued run is the
uninterrupted run of the same seed: the same files, the same tensors in the checkpoint and the policy,
the same metrics and results (wall-clock fields aside), no temporary file left behind.

A kill that lands before the run recorded anything (no config.json / checkpoint.pt yet) leaves nothing
to resume: `--resume` refuses with a clear message and the run is started again without it.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")

from focus_rs.data import make_dataset, save_dataset  # noqa: E402
from focus_rs.experiments.results import VOLATILE_FIELDS  # noqa: E402
from focus_rs.utils.checkpoint import load_checkpoint  # noqa: E402

if TYPE_CHECKING:
    from conftest import KillableCli

# Wall-clock and location fields: they differ between any two runs, interrupted or not.
CLOCK_FIELDS = {"wall_s", "wall_seconds", "wall_time_s", "seconds"}

# The train budget: the smoke preset cut down further, so a run takes seconds (FOCUS, so the
# structure stage is in the line of fire too).
TRAIN_TOML = """\
algo = "focus"
preset = "smoke"
progress = false
[structure]
max_samples = 200
options = { kernel_width = "empirical" }
[world_model]
ensemble_size = 3
num_elites = 2
hidden_dims = [16, 16]
per_output_hidden_dim = 8
weight_decays = [2.5e-5, 5e-5, 1e-4]
max_epochs = 2
max_gradient_steps = 20
[mopo]
epochs = 4
steps_per_epoch = 20
rollout_freq = 20
rollout_batch_size = 50
model_retain_rounds = 1
batch_size = 32
eval_episodes = 1
[sac]
hidden_sizes = [16, 16]
"""

SAC_FLAGS = [
    "--env", "car", "--steps", "600", "--seed", "3", "--eval-every", "150", "--eval-episodes", "1",
    "--start-steps", "100", "--update-after", "100", "--checkpoint-every", "50",
    "--sac.hidden-sizes", "16", "16", "--sac.batch-size", "32", "--no-progress",
]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# comparing two run directories
def without_clock(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: without_clock(v) for k, v in value.items() if k not in CLOCK_FIELDS}
    if isinstance(value, (list, tuple)):
        return [without_clock(v) for v in value]
    return value


def assert_same_content(a: Any, b: Any, where: str) -> None:
    """Nested checkpoint content equal: tensors and arrays bit for bit (NaN = NaN), the rest by ==."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (where, sorted(a), sorted(b) if isinstance(b, dict) else b)
        for key in a:
            assert_same_content(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_content(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b) or bool(
            torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(), b.nan_to_num())
        ), where
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), where
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b), where
    else:
        assert a == b, (where, a, b)


def csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return [{k: v for k, v in row.items() if k not in CLOCK_FIELDS} for row in csv.DictReader(handle)]


def compared_files(run: Path) -> set[str]:
    """The run's files a continued run must reproduce: all but its text log and TensorBoard events
    (a log and an event stream record the interruption by design)."""
    names = set()
    for path in run.rglob("*"):
        rel = path.relative_to(run).as_posix()
        if path.is_file() and rel != "run.log" and not rel.startswith("tensorboard/"):
            names.add(rel)
    return names


def assert_same_run(reference: Path, continued: Path) -> None:
    leftovers = [p.name for p in continued.rglob("*") if p.name.endswith(".tmp")]
    assert not leftovers, f"temporary files left in the continued run: {leftovers}"
    files = compared_files(reference)
    assert compared_files(continued) == files
    for rel in sorted(files):
        a, b = reference / rel, continued / rel
        if rel.endswith(".pt"):
            assert_same_content(without_clock(load_checkpoint(a)), without_clock(load_checkpoint(b)), rel)
        elif rel.endswith(".json"):
            assert without_clock(json.loads(a.read_text())) == without_clock(json.loads(b.read_text())), rel
        elif rel.endswith(".csv"):
            assert csv_rows(a) == csv_rows(b), rel
        else:  # figures
            assert a.read_bytes() == b.read_bytes(), rel


# ---------------------------------------------------------------------------------------------
# focus-rs train and focus-rs sac: killed, then continued with --resume
@dataclass(frozen=True)
class CleanRun:
    """A command run once uninterrupted: the reference every killed and continued run must reproduce."""

    cli: KillableCli
    folder: Path
    args: list[str]
    reference: Path
    renames: int
    seconds: float
    # A file the command writes once, at its very end (None: it writes none).
    final_file: str | None
    # Continues a killed run (--resume, or a fresh start when the kill left nothing to resume).
    continue_run: Callable[[CleanRun], subprocess.CompletedProcess]

    @property
    def run(self) -> Path:
        """Where every faulted run writes (the path its config records, so the same as the reference's)."""
        return self.folder / "run"


def clean_run(
    cli: KillableCli,
    folder: Path,
    args: list[str],
    final_file: str | None,
    continue_run: Callable[[CleanRun], subprocess.CompletedProcess],
) -> CleanRun:
    started = time.monotonic()
    clean = cli.run(args, count_file=folder / "renames")
    seconds = time.monotonic() - started
    assert clean.returncode == 0, clean.stderr[-2000:]
    # The reference is moved aside; every faulted run then writes the same path.
    (folder / "run").rename(folder / "reference")
    renames = int((folder / "renames").read_text())
    return CleanRun(cli, folder, args, folder / "reference", renames, seconds, final_file, continue_run)


def continue_train(setup: CleanRun) -> subprocess.CompletedProcess:
    done = setup.cli.run([*setup.args, "--resume"])
    if done.returncode != 0 and "config.json not found" in done.stderr:
        done = setup.cli.run(setup.args)  # killed before the run recorded itself: nothing to resume, start it again
    return done


def continue_sac(setup: CleanRun) -> subprocess.CompletedProcess:
    done = setup.cli.run([*setup.args, "--resume"])
    if done.returncode != 0 and not (setup.run / "checkpoint.pt").exists():
        assert "checkpoint.pt" in done.stderr and "does not exist" in done.stderr, done.stderr[-2000:]
        done = setup.cli.run(setup.args)  # killed before the first checkpoint: nothing to resume, start it again
    return done


def kill_and_continue(setup: CleanRun, fault_log, kill_at: int = 0, after_s: float | None = None) -> None:
    """Kill the command at its ``kill_at``-th commit point or ``after_s`` seconds in, continue it, and
    compare the result with the clean run."""
    shutil.rmtree(setup.run, ignore_errors=True)
    if kill_at:
        killed = setup.cli.run(setup.args, kill_at=kill_at)
        assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
        if setup.final_file is not None:  # a commit-point kill stops the run before its end
            assert not (setup.run / setup.final_file).exists()
    else:
        proc = setup.cli.popen(setup.args, start_new_session=True)
        time.sleep(after_s or 0.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = setup.continue_run(setup)
    if done.returncode != 0:
        fault_log.lost(f"{setup.args[0]} killed at {kill_at or f'{after_s:.1f} s'}: the continued run failed")
    assert done.returncode == 0, done.stderr[-2000:]
    assert_same_run(setup.reference, setup.run)
    fault_log.probe()


@pytest.fixture(scope="module")
def train_setup(tmp_path_factory, killable_cli) -> CleanRun:
    folder = tmp_path_factory.mktemp("train-faults")
    save_dataset(make_dataset("car", "random", size=800, seed=0), folder / "car.npz")
    (folder / "tiny.toml").write_text(f'dataset = "{folder / "car.npz"}"\n' + TRAIN_TOML)
    args = ["train", "--config", str(folder / "tiny.toml"), "--seed", "1", "--out", str(folder / "run")]
    return clean_run(killable_cli, folder, args, final_file="result.json", continue_run=continue_train)


def test_train_killed_at_a_checkpoint_commit_then_resumed(train_setup, fault_log):
    # Records, mask, model, four epochs' checkpoints, policy, result.
    assert train_setup.renames >= 8, train_setup.renames
    # The middle commit point falls in the MOPO epochs: the run has a checkpoint to resume from.
    kill_and_continue(train_setup, fault_log, kill_at=train_setup.renames // 2 + 1)


# Commit points of the clean train run (18 when written: records, mask, structure, model, four
# epochs' checkpoint and metrics, policy, result); one test per point, so each has its own timeout.
MAX_TRAIN_COMMITS = 24


def test_train_commit_points_are_all_covered(train_setup):
    assert train_setup.renames <= MAX_TRAIN_COMMITS, "raise MAX_TRAIN_COMMITS: the run has more commit points now"


@pytest.mark.slow
@pytest.mark.parametrize("kill_at", range(1, MAX_TRAIN_COMMITS + 1))
def test_train_killed_at_every_commit_point_then_resumed(train_setup, fault_log, kill_at):
    if kill_at > train_setup.renames:
        pytest.skip(f"kill point {kill_at} lies past this run's {train_setup.renames} commit points")
    kill_and_continue(train_setup, fault_log, kill_at=kill_at)


@pytest.fixture(scope="module")
def sac_setup(tmp_path_factory, killable_cli) -> CleanRun:
    folder = tmp_path_factory.mktemp("sac-faults")
    args = ["sac", *SAC_FLAGS, "--out", str(folder / "run")]
    return clean_run(killable_cli, folder, args, final_file=None, continue_run=continue_sac)


def test_sac_killed_at_a_checkpoint_commit_then_resumed(sac_setup, fault_log):
    # Several episode-end checkpoints, curves, the final checkpoint.
    assert sac_setup.renames >= 6, sac_setup.renames
    kill_and_continue(sac_setup, fault_log, kill_at=sac_setup.renames // 2 + 1)


@pytest.mark.slow
@pytest.mark.timeout(3600)  # six kill-and-resume cycles: 15 min at load 12 on 2 cores, more when busier
@pytest.mark.parametrize("command, seed", [("train", 20261216), ("sac", 20261217)])
def test_killed_at_random_moments_then_resumed(command, seed, request, fault_log):
    setup = request.getfixturevalue(f"{command}_setup")
    rng = np.random.default_rng(seed)
    for after_s in rng.uniform(0.5, setup.seconds, size=6):
        kill_and_continue(setup, fault_log, after_s=float(after_s))


# ---------------------------------------------------------------------------------------------
# focus-rs experiment run
TINY_SPEC = Path(__file__).resolve().parents[2] / "experiments" / "tiny.toml"


def stable_results(folder: Path) -> dict[str, dict[str, Any]]:
    # "resumed" records how the cell was run (a history, like the clock), not what it found.
    return {
        p.name: {k: v for k, v in json.loads(p.read_text()).items() if k not in (*VOLATILE_FIELDS, "resumed")}
        for p in sorted(folder.glob("*.json"))
    }


EXPERIMENT_RUN = ["experiment", "run", str(TINY_SPEC), "--workers", "1"]


@pytest.fixture(scope="module")
def experiment_reference(tmp_path_factory, killable_cli):
    workdir = tmp_path_factory.mktemp("experiment-faults")
    started = time.monotonic()
    clean = killable_cli.run(EXPERIMENT_RUN, cwd=workdir)
    assert clean.returncode == 0, clean.stderr[-2000:]
    seconds = time.monotonic() - started
    results = stable_results(workdir / "results" / "tiny")
    assert len(results) == 2
    shutil.rmtree(workdir)
    return workdir, results, seconds


def wait_for_group_exit(pgid: int, timeout: float = 60.0) -> None:
    """The runner's workers die with it (they watch their parent); wait until none is left."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        assert time.monotonic() < deadline, "a worker outlived the killed runner"
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.timeout(3600)  # six kill-and-resume cycles: 15 min at load 12 on 2 cores, more when busier
def test_experiment_run_killed_at_random_moments_then_rerun(experiment_reference, killable_cli, fault_log):
    workdir, reference, seconds = experiment_reference
    rng = np.random.default_rng(20261218)
    for after_s in rng.uniform(1.0, seconds, size=2):
        shutil.rmtree(workdir, ignore_errors=True)
        workdir.mkdir()
        runner = killable_cli.popen(EXPERIMENT_RUN, cwd=workdir, start_new_session=True)
        time.sleep(float(after_s))
        runner.send_signal(signal.SIGKILL)  # the runner only, as `kill -9 PID` does
        runner.wait()
        wait_for_group_exit(runner.pid)
        folder = workdir / "results" / "tiny"
        finished = {p.name: p.read_bytes() for p in folder.glob("*.json")} if folder.is_dir() else {}
        rerun = killable_cli.run(EXPERIMENT_RUN, cwd=workdir)
        if rerun.returncode != 0:
            fault_log.lost(f"experiment run killed at {after_s:.1f} s: the rerun failed")
        assert rerun.returncode == 0, rerun.stderr[-2000:]
        # Cells that had finished are skipped: their result files are untouched, byte for byte.
        for name, data in finished.items():
            assert (folder / name).read_bytes() == data, name
        assert stable_results(folder) == reference
        leftovers = [p for p in workdir.rglob("*.tmp")]
        assert not leftovers, leftovers
        fault_log.probe()
