"""Writers under SIGKILL and concurrency: `focus-rs dataset make` killed at every commit point and at
random moments, then rerun; two writers of one id at once; a killed or failed `CausalStructure.save`.
After each fault the id holds a complete dataset (the old or the new one) or nothing, and a rerun
succeeds with the expected bytes."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from focus_rs.data import dataset_fingerprint, load_dataset, make_dataset

DATASET_ID = "focus_rs/car-random-v0"
SIZE = 1500
MAKE_TIMEOUT_S = 120
MAKE = ["dataset", "make", "--env", "car", "--size", str(SIZE), "--id", DATASET_ID, "--no-progress"]


def make_args(seed: int, *extra: str) -> list[str]:
    """`focus-rs dataset make` of the test's id with root seed ``seed``."""
    return [*MAKE, "--seed", str(seed), *extra]


def make(cli, seed: int, *extra: str, kill_at: int = 0) -> subprocess.CompletedProcess:
    """That command run to its end, or SIGKILLed at its ``kill_at``-th commit point."""
    return cli.run(make_args(seed, *extra), kill_at=kill_at, timeout=MAKE_TIMEOUT_S)


@pytest.fixture
def root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))  # the child commands' environment too
    return root


@pytest.fixture(scope="module")
def references():
    return {seed: dataset_fingerprint(make_dataset("car", "random", size=SIZE, seed=seed)) for seed in (0, 1)}


def state_of(root: Path, allowed: dict[str, str]) -> str | None:
    """Which reference the id holds now ("0", "1"), None if absent; fails on anything else."""
    try:
        ds = load_dataset(DATASET_ID)
    except FileNotFoundError:
        return None
    fp = dataset_fingerprint(ds)
    assert fp in allowed.values(), "the id holds a dataset that is neither the old nor the new one"
    return next(k for k, v in allowed.items() if v == fp)


def no_leftovers_after_rerun(root: Path) -> None:
    hidden = [p.name for p in root.iterdir() if p.name.startswith(".focus-rs-tmp")]
    assert not hidden, hidden


def test_kill_at_every_commit_point_of_make_then_rerun(root, references, fault_log, killable_cli, tmp_path):
    # Count the renames of a clean overwrite (so every commit point, including the swap, is hit).
    assert make(killable_cli, 1).returncode == 0
    k = 1
    while True:
        old = state_of(root, {"1": references[1], "0": references[0]})
        extra = ("--overwrite", "--npz", str(tmp_path / "d.npz"))
        proc = make(killable_cli, 0, *extra, kill_at=k)
        if proc.returncode == 0:
            break  # k is past the last commit point
        assert proc.returncode == -signal.SIGKILL, proc.stderr
        after = state_of(root, {"1": references[1], "0": references[0]})
        if after is None:
            fault_log.lost(f"kill at rename {k}: id empty after the kill (before {old})")
        assert after is not None, f"killed at rename {k}: the id lost its dataset"
        rerun = make(killable_cli, 0, *extra)
        assert rerun.returncode == 0, rerun.stderr
        assert state_of(root, {"0": references[0]}) == "0"
        npz = load_dataset(tmp_path / "d.npz")
        assert dataset_fingerprint(npz) == references[0]
        no_leftovers_after_rerun(root)
        assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
        # Back to the old dataset for the next kill point.
        assert make(killable_cli, 1, "--overwrite").returncode == 0
        fault_log.probe()
        k += 1
    assert k >= 3  # the temp-root move, the swap and the npz commit were all reached


def kill_at_random_moments(root, references, fault_log, killable_cli, kills: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    start = time.monotonic()
    assert make(killable_cli, 0).returncode == 0
    duration = time.monotonic() - start
    for i in range(kills):
        overwrite = bool(i % 2)
        if overwrite:
            assert make(killable_cli, 1, "--overwrite").returncode == 0
        else:
            load_dataset(DATASET_ID)  # exists
            import shutil

            shutil.rmtree(root / "focus_rs" / "car-random-v0")
        proc = killable_cli.popen(make_args(0, *(["--overwrite"] if overwrite else [])))
        time.sleep(float(rng.uniform(0.2, duration * 1.1)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        after = state_of(root, {"0": references[0], "1": references[1]})
        if overwrite and after is None:
            fault_log.lost(f"random kill {i}: overwrite lost the old dataset")
        assert not (overwrite and after is None)
        rerun = make(killable_cli, 0, "--overwrite")
        assert rerun.returncode == 0, rerun.stderr
        assert state_of(root, {"0": references[0]}) == "0"
        no_leftovers_after_rerun(root)
        fault_log.probe()


def test_kill_make_at_random_moments_quick(root, references, fault_log, killable_cli):
    kill_at_random_moments(root, references, fault_log, killable_cli, kills=2, seed=1)


@pytest.mark.slow
def test_kill_make_at_random_moments_many(root, references, fault_log, killable_cli):
    kill_at_random_moments(root, references, fault_log, killable_cli, kills=12, seed=2)


def test_two_concurrent_makes_of_one_id(root, references, fault_log, killable_cli):
    for _attempt in range(2):
        procs = [
            killable_cli.popen(make_args(seed), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for seed in (0, 1)
        ]
        outs = [p.communicate(timeout=120) for p in procs]
        codes = [p.returncode for p in procs]
        assert sorted(codes)[0] == 0 and codes.count(0) == 1, (codes, [o[1][-300:] for o in outs])
        loser = outs[codes.index(1 if 1 in codes else max(codes))][1]
        assert "being written by pid" in loser or "already exists" in loser, loser[-500:]
        winner_seed = codes.index(0)
        assert state_of(root, references and {str(winner_seed): references[winner_seed]}) == str(winner_seed)
        no_leftovers_after_rerun(root)
        import shutil

        shutil.rmtree(root / "focus_rs" / "car-random-v0")
        fault_log.probe(faults=1)


SAVE_AND_DIE = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, sys.argv[2])
    from test_fault_loaders import make_structure
    real = os.replace
    os.replace = lambda *a: os.kill(os.getpid(), signal.SIGKILL)
    make_structure().save(sys.argv[1])
    """
)


def test_killed_and_failed_structure_saves_leave_nothing_harmful(tmp_path, fault_log, killable_cli, monkeypatch):
    from test_fault_loaders import make_structure

    from focus_rs import CausalStructure

    target = tmp_path / "structure.json"
    make_structure().save(target)
    before = target.read_bytes()
    script = [sys.executable, "-c", SAVE_AND_DIE, str(target), str(Path(__file__).parent)]
    proc = subprocess.run(script, env=killable_cli.env(), capture_output=True, text=True, timeout=MAKE_TIMEOUT_S)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert target.read_bytes() == before  # the old structure is intact
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "structure.json"]
    assert all(name.startswith(".") and not name.endswith(".json") for name in leftovers), leftovers
    fault_log.probe()
    # A save that fails while writing removes its temporary file.
    import focus_rs.utils.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("disk full (simulated)")))
    with pytest.raises(OSError, match="simulated"):
        make_structure().save(tmp_path / "other.json")
    monkeypatch.undo()
    assert not [p for p in tmp_path.iterdir() if "other.json" in p.name]
    CausalStructure.load(target)
    fault_log.probe()
