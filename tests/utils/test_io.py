"""The atomic write's leftovers: only a killed write's temporary files are cleared, and only in the
folder asked for."""

from __future__ import annotations

import tempfile

import pytest

from focus_rs.utils.io import atomic_write_text, remove_abandoned_temporaries


def test_remove_abandoned_temporaries_clears_only_killed_writes(tmp_path):
    # The name a write killed between its temporary file and the rename leaves (same mkstemp call).
    _, abandoned = tempfile.mkstemp(prefix=".metrics.csv.", suffix=".tmp", dir=tmp_path)
    atomic_write_text("epoch\n1\n", tmp_path / "metrics.csv")
    kept = [tmp_path / "notes.tmp", tmp_path / ".hidden.tmp", tmp_path / "metrics.csv"]
    for path in kept[:2]:
        path.write_text("the user's")
    (tmp_path / "sub").mkdir()
    _, nested = tempfile.mkstemp(prefix=".other.json.", suffix=".tmp", dir=tmp_path / "sub")
    removed = remove_abandoned_temporaries(tmp_path)
    assert [p.name for p in removed] == [tmp_path.joinpath(abandoned).name]
    assert not tmp_path.joinpath(abandoned).exists()
    assert all(path.exists() for path in kept)
    assert tmp_path.joinpath("sub", nested).exists()  # a sub-folder may be another writer's
    assert (tmp_path / "metrics.csv").read_text() == "epoch\n1\n"
    assert remove_abandoned_temporaries(tmp_path / "missing") == []


def test_a_run_directory_refused_before_it_records_anything_is_removed(tmp_path):
    from focus_rs.utils.io import discarded_if_nothing_recorded

    fresh = tmp_path / "run"
    with pytest.raises(ValueError, match="unknown env"):
        with discarded_if_nothing_recorded(fresh, keep=("run.log",)):
            fresh.mkdir()
            (fresh / "run.log").write_text("starting\n")
            raise ValueError("unknown env")
    assert not fresh.exists()
    # Once the run has written anything else, the directory is the user's: it stays.
    with pytest.raises(ValueError):
        with discarded_if_nothing_recorded(fresh, keep=("run.log",)):
            fresh.mkdir()
            (fresh / "config.json").write_text("{}")
            raise ValueError("later failure")
    assert (fresh / "config.json").is_file()
    # A directory that existed before is never removed, even if empty.
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(ValueError):
        with discarded_if_nothing_recorded(existing, keep=("run.log",)):
            raise ValueError("refused")
    assert existing.is_dir()
