"""Every loader under corrupt, truncated and crafted files: one clear error naming the file, or (where
the format has no checksum) a dataset that still passes validation; never another exception, never
code run from the file."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from focus_rs import CausalStructure, InvalidInputError
from focus_rs.data import DatasetValidationError, TransitionDataset, load_dataset, make_dataset

SEED = 20261216


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="module")
def small():
    return make_dataset("car", "random", size=150, seed=0)


def corruptions(data: bytes, seed: int, flips: int = 6):
    """(name, bytes) pairs: truncations, bit flips, garbage, and the empty file."""
    rng = np.random.default_rng(seed)
    yield "empty", b""
    for frac in (0.01, 0.25, 0.5, 0.9, 0.999):
        yield f"truncated-{frac}", data[: int(len(data) * frac)]
    for _k in range(flips):
        pos = int(rng.integers(len(data)))
        flipped = bytearray(data)
        flipped[pos] ^= 1 << int(rng.integers(8))
        yield f"bitflip-{pos}", bytes(flipped)
    yield "garbage", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    yield "not-utf8-text", b"\xff\xfe\xfa not text \x80\x81"


def one_line_naming(exc: BaseException, path: Path) -> None:
    message = str(exc)
    assert "\n" not in message, message
    assert str(path) in message or path.name in message, message


def check_dataset_load(path: Path, fault_log) -> None:
    try:
        ds = load_dataset(path)
    except (DatasetValidationError, FileNotFoundError) as exc:
        one_line_naming(exc, path)
    else:
        assert isinstance(ds, TransitionDataset)  # a flip in unchecked bytes: still a valid dataset
    fault_log.probe()


@pytest.mark.parametrize("suffix", [".npz", ".hdf5"])
def test_corrupt_dataset_files(suffix, small, tmp_path, fault_log):
    good = small.save(tmp_path / f"good{suffix}")
    for name, data in corruptions(good.read_bytes(), SEED):
        bad = tmp_path / f"bad-{name}{suffix}"
        bad.write_bytes(data)
        check_dataset_load(bad, fault_log)


def test_crafted_npz_files(small, tmp_path, fault_log):
    arrays = small.arrays()
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    cases = {
        "object-array": {**arrays, "rewards": np.array([Evil()] * len(small), dtype=object)},
        "missing-array": {k: v for k, v in arrays.items() if k != "terminals"},
        "string-dtype": {**arrays, "actions": np.array(["x"] * len(small))},
        "complex-dtype": {**arrays, "rewards": small.rewards.astype(np.complex64)},
        "short-array": {**arrays, "next_observations": small.next_observations[:-3]},
        "3d-observations": {**arrays, "observations": small.observations[:, :, None]},
        "flags-not-01": {**arrays, "terminals": np.full(len(small), 2, np.int8)},
        "nan-reward": {**arrays, "rewards": np.where(np.arange(len(small)) == 9, np.nan, small.rewards)},
        "metadata-not-json": {**arrays, "focus_rs_metadata": np.array("{not json")},
        "metadata-a-list": {**arrays, "focus_rs_metadata": np.array("[1, 2]")},
        "metadata-an-array": {**arrays, "focus_rs_metadata": np.arange(3)},
    }
    expected_word = {
        "object-array": "rewards",
        "missing-array": "terminals",
        "string-dtype": "actions",
        "complex-dtype": "rewards",
        "short-array": "next_observations",
        "3d-observations": "observations",
        "flags-not-01": "terminals",
        "nan-reward": "rewards",
        "metadata-not-json": "JSON",
        "metadata-a-list": "object",
        "metadata-an-array": "JSON string",
    }
    for name, content in cases.items():
        path = tmp_path / f"{name}.npz"
        with open(path, "wb") as handle:
            np.savez(handle, **content)  # numpy pickles the object array into the file
        with pytest.raises(DatasetValidationError, match=expected_word[name]) as info:
            load_dataset(path)
        one_line_naming(info.value, path)
        fault_log.probe()
    assert not marker.exists()
    # A lone array where an archive is expected, under either name.
    np.save(tmp_path / "lone.npy", small.observations)
    os.replace(tmp_path / "lone.npy", tmp_path / "lone.npz")
    with pytest.raises(DatasetValidationError, match="single array"):
        load_dataset(tmp_path / "lone.npz")
    np.save(tmp_path / "lone.npy", small.observations)
    with pytest.raises(DatasetValidationError, match="single .npy array"):
        load_dataset(tmp_path / "lone.npy")
    # A raw pickle named .npz: refused, nothing run.
    (tmp_path / "pickle.npz").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(DatasetValidationError, match="pickled data is never loaded"):
        load_dataset(tmp_path / "pickle.npz")
    assert not marker.exists()
    # A zip holding something else.
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(DatasetValidationError, match="lacks arrays"):
        load_dataset(tmp_path / "other.npz")
    fault_log.probe(faults=4)


def test_crafted_hdf5_files(small, tmp_path, fault_log):
    import h5py

    def write(name, build):
        path = tmp_path / f"{name}.hdf5"
        with h5py.File(path, "w") as handle:
            build(handle)
        return path

    def full(handle, skip=()):
        for k, v in small.arrays().items():
            if k not in skip:
                handle.create_dataset(k, data=v)

    cases = {
        "group-not-array": (lambda h: (full(h, skip=("rewards",)), h.create_group("rewards")), "rewards"),
        "metadata-not-utf8": (
            lambda h: (full(h), h.attrs.__setitem__("focus_rs_metadata", np.void(b"\xff\xfe"))),
            "metadata",
        ),
        "metadata-bytes-not-utf8": (
            lambda h: (full(h), h.attrs.__setitem__("focus_rs_metadata", np.bytes_(b"\xff\xfe{"))),
            "UTF-8",
        ),
        "metadata-bad-json": (lambda h: (full(h), h.attrs.__setitem__("focus_rs_metadata", "{oops")), "JSON"),
        "vlen-strings": (
            lambda h: (
                full(h, skip=("actions",)),
                h.create_dataset("actions", data=np.array(["a"] * len(small), dtype=object), dtype=h5py.string_dtype()),
            ),
            "actions",
        ),
        "missing": (lambda h: full(h, skip=("timeouts",)), "timeouts"),
    }
    for name, (build, word) in cases.items():
        path = write(name, build)
        with pytest.raises(DatasetValidationError, match=word) as info:
            load_dataset(path)
        one_line_naming(info.value, path)
        fault_log.probe()


def test_corrupt_minari_folders(small, minari_root, fault_log):
    small.save("focus_rs/car-random-v0")
    folder = minari_root / "focus_rs" / "car-random-v0"
    files = {"metadata.json": folder / "data" / "metadata.json", "main_data.hdf5": folder / "data" / "main_data.hdf5"}
    originals = {k: p.read_bytes() for k, p in files.items()}
    extra = {
        "metadata.json": [
            ("not-an-object", b"[1, 2, 3]"),
            ("missing-fields", b"{}"),
            ("wrong-types", json.dumps({**json.loads(originals["metadata.json"]), "observation_space": 7}).encode()),
        ]
    }
    for key, path in files.items():
        for name, data in [*corruptions(originals[key], SEED, flips=3), *extra.get(key, [])]:
            path.write_bytes(data)
            for target in ("focus_rs/car-random-v0", folder):
                try:
                    ds = load_dataset(target)
                except (DatasetValidationError, FileNotFoundError) as exc:
                    assert "\n" not in str(exc) and "car-random-v0" in str(exc), (name, exc)
                else:
                    assert isinstance(ds, TransitionDataset), name
                fault_log.probe()
        path.write_bytes(originals[key])
    assert load_dataset("focus_rs/car-random-v0").content_equal(small)
    with pytest.raises(DatasetValidationError, match="not a Minari dataset"):
        load_dataset(minari_root)
    fault_log.probe()


def make_structure():
    pvalues = np.random.default_rng(0).uniform(size=(4, 3)) ** 3
    return CausalStructure(
        pvalues=pvalues,
        mask=pvalues <= 0.05,
        threshold=0.05,
        edge_frequency=(pvalues <= 0.05).astype(float),
        statistics=np.ones((4, 3)),
        repeat_pvalues=pvalues[None],
        repeat_thresholds=[0.05],
        input_names=["s0", "s1", "s2", "a0"],
        target_names=["s0'", "s1'", "s2'"],
        n_states=3,
        n_actions=1,
        n_samples=500,
        samples_per_sweep=500,
        sweeps=1,
        options={"test": "kci"},
        version="0.1.0",
    )


def test_corrupt_structure_files(tmp_path, fault_log):
    good = Path(make_structure().save(tmp_path / "structure.json"))
    data = good.read_bytes()
    crafted = [
        ("a-list", b"[]"),
        ("wrong-format", json.dumps({"format": "x"}).encode()),
        ("nan", data.replace(b"0.05", b"NaN", 1)),
        ("huge-int", data.replace(b'"n_samples": 500', b'"n_samples": 1e999')),
    ]
    for name, content in [*corruptions(data, SEED), *crafted]:
        bad = tmp_path / f"{name}.json"
        bad.write_bytes(content)
        try:
            CausalStructure.load(bad)
        except InvalidInputError as exc:
            one_line_naming(exc, bad)
        fault_log.probe()


def test_corrupt_world_model_dirs(tmp_path, fault_log):
    torch = pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")
    from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

    config = WorldModelConfig(ensemble_size=2, num_elites=1, hidden_dims=(8, 8), weight_decays=(0.0, 0.0, 0.0))
    model = EnsembleDynamics(3, 1, config, seed=0)
    good = tmp_path / "good"
    model.save(good)
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    unnamed: list[str] = []
    for file_name in ("model.json", "weights.pt"):
        original = (good / file_name).read_bytes()
        evil = tmp_path / "evil.pt"
        torch.save({"w": Evil()}, evil)
        crafted = (
            [("pickle", evil.read_bytes())]
            if file_name == "weights.pt"
            else [("not-object", b"[]"), ("missing", b"{}")]
        )
        for name, data in [*corruptions(original, SEED, flips=3), *crafted]:
            bad = tmp_path / f"{file_name}-{name}"
            if bad.exists():
                continue
            import shutil

            shutil.copytree(good, bad)
            (bad / file_name).write_bytes(data)
            try:
                EnsembleDynamics.load(bad)
            except (ValueError, FileNotFoundError, TypeError) as exc:
                if not (str(bad) in str(exc) or "model.json" in str(exc) or "weights" in str(exc)):
                    unnamed.append(f"{file_name} {name}: {str(exc)[:80]}")
            fault_log.probe()
    assert not marker.exists()
    assert not unnamed, unnamed


def test_crafted_checkpoints_run_nothing(tmp_path, fault_log):
    torch = pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")
    from focus_rs.utils.checkpoint import CheckpointError, atomic_save, load_checkpoint

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"agent": Evil()}, tmp_path / "zip-format.pt")
    (tmp_path / "raw-pickle.pt").write_bytes(pickle.dumps({"agent": Evil()}))
    torch.save({"agent": Evil()}, tmp_path / "legacy.pt", _use_new_zipfile_serialization=False)
    for name in ("zip-format.pt", "raw-pickle.pt", "legacy.pt"):
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(tmp_path / name)
        assert "\n" not in str(info.value).split(": ", 1)[0]
        fault_log.probe()
    assert not marker.exists()
    good = atomic_save({"step": 3, "weights": torch.zeros(4), "replay": np.arange(5.0)}, tmp_path / "good.pt")
    for name, data in corruptions(good.read_bytes(), SEED):
        bad = tmp_path / f"bad-{name}.pt"
        bad.write_bytes(data)
        try:
            load_checkpoint(bad, ("step", "weights", "replay"))
        except CheckpointError as exc:
            assert str(bad) in str(exc)
        fault_log.probe()
    assert not marker.exists()


def test_arrays_declaring_impossible_sizes_are_refused_before_allocation(small, tmp_path, fault_log):
    """A header claiming 24 TB (a few bytes stored, or compressed) must not make the loader try."""
    import io

    import h5py
    from numpy.lib import format as npy_format

    header = io.BytesIO()
    npy_format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10**12, 6)})
    member = header.getvalue() + b"\0" * 64
    for compression, word in (
        (zipfile.ZIP_STORED, "only 192 bytes are stored"),
        (zipfile.ZIP_DEFLATED, "memory available"),
    ):
        path = tmp_path / f"huge-{compression}.npz"
        with zipfile.ZipFile(path, "w", compression=compression) as archive:
            for key, value in small.arrays().items():
                if key != "observations":
                    buffer = io.BytesIO()
                    np.save(buffer, value)
                    archive.writestr(f"{key}.npy", buffer.getvalue())
            archive.writestr("observations.npy", member)
        with pytest.raises(DatasetValidationError, match=f"'observations' declares shape.*{word}") as info:
            load_dataset(path)
        one_line_naming(info.value, path)
        fault_log.probe()
    path = tmp_path / "huge.hdf5"
    with h5py.File(path, "w") as handle:
        for key, value in small.arrays().items():
            if key != "rewards":
                handle.create_dataset(key, data=value)
        handle.create_dataset("rewards", shape=(10**13,), dtype="f4", chunks=(1024,))  # nothing written
    assert path.stat().st_size < 1_000_000
    with pytest.raises(DatasetValidationError, match="'rewards' declares shape.*memory available"):
        load_dataset(path)
    fault_log.probe()


MASK_CRAFTED = [
    ("a-string", b'"all"'),
    ("no-mask-key", b'{"edges": []}'),
    ("wrong-shape", b'{"mask": [[1, 0]]}'),
    ("strings", json.dumps({"mask": [["yes"] * 6] * 7}).encode()),
    ("halves", json.dumps({"mask": [[0.5] * 6] * 7}).encode()),
    ("twos", json.dumps({"mask": [[2] * 6] * 7}).encode()),
    ("ragged", json.dumps({"mask": [[1] * 6] * 6 + [[1]]}).encode()),
    ("nested-deeper", json.dumps({"mask": [[[1]] * 6] * 7}).encode()),
]


def test_corrupt_mask_files(tmp_path, fault_log):
    from focus_rs.envs.masks import MaskFileError, load_mask_file

    mask = np.eye(7, 6, dtype=bool)
    good = json.dumps({"mask": mask.astype(int).tolist(), "accuracy_vs_true_mask": 0.5}).encode()
    (tmp_path / "good.json").write_bytes(good)
    assert np.array_equal(load_mask_file(tmp_path / "good.json", (7, 6)), mask)
    (tmp_path / "bare.json").write_text(json.dumps(mask.tolist()))
    assert np.array_equal(load_mask_file(tmp_path / "bare.json", (7, 6)), mask)
    for name, data in [*corruptions(good, SEED), *MASK_CRAFTED]:
        path = tmp_path / f"mask-{name}.json"
        path.write_bytes(data)
        try:
            loaded = load_mask_file(path, (7, 6))
        except MaskFileError as exc:
            one_line_naming(exc, path)
        else:
            assert name.startswith("bitflip") and loaded.dtype == bool and loaded.shape == (7, 6), name
        fault_log.probe()
    with pytest.raises(FileNotFoundError):
        load_mask_file(tmp_path / "absent.json", (7, 6))


def test_corrupt_mask_files_given_to_the_pipeline(small, tmp_path, fault_log, monkeypatch):
    """A mask file (`structure.mask`, the format of a run's mask.json) that is corrupt or not a
    boolean (7, 6) matrix must be refused with an error naming the file, before the model stage."""
    pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")
    from focus_rs.algos import pipeline, stages

    class ReachedModelStage(Exception):
        pass

    def stop(*args, **kwargs):
        raise ReachedModelStage

    monkeypatch.setattr(stages, "EnsembleDynamics", stop)
    good = json.dumps({"mask": np.ones((7, 6), int).tolist()}).encode()
    problems = []
    for name, data in [*corruptions(good, SEED, flips=4), *MASK_CRAFTED]:
        path = tmp_path / f"mask-{name}.json"
        path.write_bytes(data)
        config = pipeline.TrainConfig(
            algo="focus", out=None, progress=False, structure=pipeline.StructureSettings(mask=str(path))
        )
        try:
            pipeline.run_pipeline(config, small)
        except ReachedModelStage:
            if name.startswith("bitflip"):
                continue  # a flip that keeps a valid 0/1 matrix (e.g. in a separator) is a valid mask
            problems.append(f"{name}: accepted")
        except (ValueError, FileNotFoundError, TypeError) as exc:
            if path.name not in str(exc) or "\n" in str(exc):
                problems.append(f"{name}: {type(exc).__name__} without the file: {str(exc)[:60]}")
        except Exception as exc:  # noqa: BLE001 - any other type is a finding
            problems.append(f"{name}: raw {type(exc).__name__}: {str(exc)[:60]}")
        fault_log.probe()
    assert not problems, problems
