"""Dataset storage under misuse: ids checked before any write, no silent overwrite, one writer per id,
interrupted overwrites repaired, close matches for a mistyped id, the content fingerprint."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from focus_rs.data import (
    TransitionDataset,
    dataset_fingerprint,
    dataset_writer,
    load_dataset,
    make_dataset,
    save_dataset,
    validate_dataset_id,
)
from focus_rs.utils.locking import LockedError


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "deep" / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="module")
def small():
    return make_dataset("car", "random", size=120, seed=0)


def tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize(
    "bad",
    [
        "../../x/y-random-v0",
        "../y-random-v0",
        "focus_rs/../../y-v0",
        "/tmp/abs-random-v0",
        "~/x-v0",
        "a//b-v0",
        "a/./b-v0",
        "",
        "a/b c-v0",
        "a/b;rm-v0",
        "a/b\\c-v0",
        "a/bé-v0",
        "car-random",
        "a/",
    ],
)
def test_bad_ids_are_refused_before_anything_is_written(bad, small, tmp_path, minari_root):
    before = tree(tmp_path)
    with pytest.raises(ValueError, match="dataset id"):
        save_dataset(small, bad)
    with pytest.raises(ValueError, match="dataset id"):
        with dataset_writer(bad):
            pass
    assert tree(tmp_path) == before
    assert not (tmp_path / "x").exists() and not (tmp_path / "deep" / "y-random-v0").exists()


def test_good_ids_pass():
    for good in ("focus_rs/car-random-v0", "car-random-v12", "a/b/c_d-mixed-50-v0"):
        assert validate_dataset_id(good) == good
    assert validate_dataset_id("someone/car-test", for_writing=False) == "someone/car-test"


def test_existing_id_refused_at_the_first_check_before_any_build(small, minari_root):
    save_dataset(small, "focus_rs/car-random-v0")
    with pytest.raises(FileExistsError, match="--overwrite"):
        with dataset_writer("focus_rs/car-random-v0"):
            pytest.fail("the body (the build) must not run")


def test_id_appearing_during_the_write_is_refused_at_the_commit(small, minari_root, monkeypatch):
    """Another program puts a dataset at the id while ours is being built: ours must not replace it."""
    import shutil

    import focus_rs.data.storage as storage

    other = make_dataset("car", "random", size=80, seed=5)
    save_dataset(other, "focus_rs/elsewhere-v0")
    foreign = minari_root / "focus_rs" / "elsewhere-v0"
    real = storage._episode_buffers

    def foreign_write_meanwhile(ds):
        # What a program that does not take the lock might do meanwhile (a copy, an rsync).
        shutil.copytree(foreign, minari_root / "focus_rs" / "car-random-v0")
        return real(ds)

    with monkeypatch.context() as patch:
        patch.setattr(storage, "_episode_buffers", foreign_write_meanwhile)
        with pytest.raises(FileExistsError, match="already exists"):
            save_dataset(small, "focus_rs/car-random-v0")
    assert load_dataset("focus_rs/car-random-v0").content_equal(other)
    assert not [p for p in minari_root.iterdir() if p.name.startswith(".focus-rs-tmp")]


HOLD_ID = textwrap.dedent(
    """
    import sys, time
    from focus_rs.data import dataset_writer
    with dataset_writer(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(60)
    """
)


def test_concurrent_writer_of_an_id_fails_at_once_naming_the_holder(small, minari_root):
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD_ID, "focus_rs/car-random-v0"],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(LockedError, match=f"pid {proc.pid}") as info:
            save_dataset(small, "focus_rs/car-random-v0")
        assert "focus_rs/car-random-v0" in str(info.value) and "dataset id" in str(info.value)
        assert not (minari_root / "focus_rs" / "car-random-v0").exists()
    finally:
        proc.kill()
        proc.wait()
    save_dataset(small, "focus_rs/car-random-v0")  # the dead holder's lock is gone
    assert load_dataset("focus_rs/car-random-v0").content_equal(small)


def test_an_overwrite_killed_between_the_two_renames_loses_nothing(small, minari_root):
    import focus_rs.data.storage as storage

    save_dataset(small, "focus_rs/car-random-v0")
    final = minari_root / "focus_rs" / "car-random-v0"
    # The state a writer killed right after moving the old dataset aside leaves behind.
    stale = minari_root / f".focus-rs-tmp-{storage._flat_id('focus_rs/car-random-v0')}#dead"
    stale.mkdir()
    os.rename(final, stale / "replaced")
    assert load_dataset  # the id is missing now
    with dataset_writer("focus_rs/car-random-v0", overwrite=True):
        assert final.is_dir()  # put back before anything else happens
    assert not stale.exists()
    assert load_dataset("focus_rs/car-random-v0").content_equal(small)


def test_files_refuse_overwrite_unless_asked(small, tmp_path):
    for name in ("d.npz", "d.hdf5"):
        small.save(tmp_path / name)
        with pytest.raises(FileExistsError, match="overwrite"):
            small.save(tmp_path / name)
        other = make_dataset("car", "random", size=50, seed=9)
        assert other.save(tmp_path / name, overwrite=True) == tmp_path / name
        assert load_dataset(tmp_path / name).content_equal(other)
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["d.hdf5", "d.npz"]


def test_stale_temp_files_of_a_killed_file_writer_are_removed(small, tmp_path):
    leftover = tmp_path / ".d.npz.abc123.tmp.npz"
    leftover.write_bytes(b"half written")
    small.save(tmp_path / "d.npz")
    assert not leftover.exists()


def test_mistyped_id_gets_close_matches(small, minari_root):
    save_dataset(small, "focus_rs/car-random-v0")
    with pytest.raises(FileNotFoundError, match="did you mean 'focus_rs/car-random-v0'"):
        load_dataset("focus_rs/car-randmo-v0")
    with pytest.raises(FileNotFoundError, match="no local Minari dataset") as info:
        load_dataset("zzzz/qqqq-v9")
    assert "did you mean" not in str(info.value)
    with pytest.raises(FileNotFoundError, match="not a dataset id"):
        load_dataset("./no/such/file")


def test_load_accepts_every_documented_form(small, tmp_path, minari_root):
    save_dataset(small, "focus_rs/car-random-v0")
    small.save(tmp_path / "d.npz")
    small.save(tmp_path / "d.h5")
    folder = minari_root / "focus_rs" / "car-random-v0"
    for target in (
        "focus_rs/car-random-v0",
        "focus_rs/car-random",
        folder,
        folder / "data",
        str(folder),
        tmp_path / "d.npz",
        str(tmp_path / "d.h5"),
    ):
        assert load_dataset(target).content_equal(small), target


def test_fingerprint_covers_values_dtypes_shapes_and_order(small):
    same = make_dataset("car", "random", size=120, seed=0)
    fp = dataset_fingerprint(small)
    assert len(fp) == 64 and fp == dataset_fingerprint(same)
    assert dataset_fingerprint(make_dataset("car", "random", size=120, seed=1)) != fp
    arrays = {k: v.copy() for k, v in small.arrays().items()}
    arrays["rewards"][7] = np.nextafter(arrays["rewards"][7], np.float32(np.inf))
    assert dataset_fingerprint(TransitionDataset(**arrays, metadata=small.metadata)) != fp
    # Metadata is not part of it; the number of rows is.
    assert dataset_fingerprint(TransitionDataset(**small.arrays(), metadata={})) == fp
    assert dataset_fingerprint(small.select(np.arange(100))) != fp
    with pytest.raises(TypeError):
        dataset_fingerprint(small.arrays())
