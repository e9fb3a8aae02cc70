"""atomic_save / load_checkpoint: a crash mid-write keeps the old file; clear errors on bad files."""

import os

import numpy as np
import pytest
import torch

from focus_rs.utils.checkpoint import CheckpointError, atomic_save, atomic_write_bytes, load_checkpoint


def test_round_trip_with_tensors_arrays_and_rng_states(tmp_path):
    path = tmp_path / "ck.pt"
    rng = np.random.default_rng(1)
    obj = {"w": torch.arange(5.0), "a": np.arange(3), "rng": rng.bit_generator.state, "step": 7}
    atomic_save(obj, path)
    back = load_checkpoint(path, expected_keys=("w", "a", "rng", "step"))
    assert torch.equal(back["w"], obj["w"]) and np.array_equal(back["a"], obj["a"]) and back["step"] == 7
    restored = np.random.default_rng(0)
    restored.bit_generator.state = back["rng"]
    assert restored.random() == rng.random()
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]


def test_crash_during_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "ck.pt"
    atomic_save({"version": 1}, path)
    old_bytes = path.read_bytes()

    def crash(_fd):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError, match="simulated"):
        atomic_save({"version": 2, "big": torch.zeros(10_000)}, path)
    monkeypatch.undo()
    assert path.read_bytes() == old_bytes
    assert load_checkpoint(path)["version"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ck.pt"]


def test_interrupt_while_writing_bytes_also_cleans_up(tmp_path, monkeypatch):
    path = tmp_path / "curve.csv"
    atomic_write_bytes(b"old\n", path)
    monkeypatch.setattr(os, "replace", lambda *_a: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(b"new\n", path)
    monkeypatch.undo()
    assert path.read_bytes() == b"old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["curve.csv"]


def test_clear_errors_for_missing_corrupt_and_mismatched_files(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a torch file")
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(bad)
    good = tmp_path / "good.pt"
    atomic_save({"agent": 1}, good)
    with pytest.raises(CheckpointError, match=r"lacks keys \['buffer'\]"):
        load_checkpoint(good, expected_keys=("agent", "buffer"))
    listing = tmp_path / "list.pt"
    atomic_save([1, 2], listing)
    with pytest.raises(CheckpointError, match="expected a dict"):
        load_checkpoint(listing)


class _RunsACommand:
    """Unpickling this calls os.system: what a crafted checkpoint in a shared run directory does."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("name", ["policy.pt", "checkpoints/last.pt", "checkpoint.pt"])
def test_a_crafted_pickle_is_refused_and_runs_nothing(tmp_path, name):
    marker = tmp_path / "pwned"
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"actor": _RunsACommand(marker), "format": 1}, path)  # torch.save pickles the object
    with pytest.raises(CheckpointError, match="refusing to unpickle"):
        load_checkpoint(path)
    assert not marker.exists()


def test_numpy_arrays_and_scalars_round_trip_without_pickled_numpy(tmp_path):
    path = tmp_path / "ck.pt"
    obj = {
        "low": np.array([-1.0, -2.0], dtype=np.float32),
        "buffer": {"obs": np.zeros((3, 2)), "done": np.array([True, False, True])},
        "curve": [{"ret": np.float64(1.5), "step": np.int64(3)}],
        "pair": (np.arange(2), 4),
    }
    atomic_save(obj, path)
    back = load_checkpoint(path)
    assert back["low"].dtype == np.float32 and np.array_equal(back["low"], obj["low"])
    assert back["buffer"]["done"].dtype == np.bool_ and np.array_equal(back["buffer"]["done"], obj["buffer"]["done"])
    assert type(back["curve"][0]["ret"]) is float and type(back["curve"][0]["step"]) is int
    assert isinstance(back["pair"], tuple) and np.array_equal(back["pair"][0], np.arange(2))
    # The file itself loads under torch's weights-only unpickler with no allow-listed globals.
    torch.load(path, weights_only=True)


def test_object_arrays_are_refused_at_save(tmp_path):
    with pytest.raises(TypeError, match="dtype object"):
        atomic_save({"bad": np.array([object()])}, tmp_path / "ck.pt")
