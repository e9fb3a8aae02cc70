"""CausalStructure: accuracy, text, plot, and the JSON save/load round trip with validation."""

import json

import numpy as np
import pytest

from focus_rs import CausalStructure, InvalidInputError


def make_structure(n_states=3, n_actions=1, seed=0):
    rng = np.random.default_rng(seed)
    shape = (n_states + n_actions, n_states)
    pvalues = rng.uniform(size=shape) ** 3
    pvalues[0, 0] = 0.0  # an underflowed p-value must survive the round trip
    threshold = 0.05
    return CausalStructure(
        pvalues=pvalues,
        mask=pvalues <= threshold,
        threshold=threshold,
        edge_frequency=(pvalues <= threshold).astype(float),
        statistics=rng.gamma(2.0, size=shape),
        repeat_pvalues=pvalues[None],
        repeat_thresholds=[threshold],
        input_names=[f"s{k}" for k in range(n_states)] + [f"a{k}" for k in range(n_actions)],
        target_names=[f"s{k}'" for k in range(n_states)],
        n_states=n_states,
        n_actions=n_actions,
        n_samples=500,
        samples_per_sweep=500,
        sweeps=1,
        options={"test": "kci", "rule": "temporal", "threshold": "alpha(0.05)", "seed": 3},
        version="0.1.0",
    )


def test_save_load_round_trip_is_exact(tmp_path):
    structure = make_structure()
    path = structure.save(tmp_path / "structure.json")
    loaded = CausalStructure.load(path)
    for field in ("pvalues", "mask", "edge_frequency", "statistics"):
        original, restored = getattr(structure, field), getattr(loaded, field)
        assert restored.dtype == original.dtype
        np.testing.assert_array_equal(restored, original)
    assert loaded.threshold == structure.threshold
    assert loaded.input_names == structure.input_names
    assert loaded.target_names == structure.target_names
    assert loaded.options == structure.options
    assert loaded.version == structure.version
    assert (loaded.n_states, loaded.n_actions, loaded.n_samples) == (3, 1, 500)
    data = json.loads((tmp_path / "structure.json").read_text())
    assert data["format"] == "focus-rs/causal-structure" and data["version"] == "0.1.0"


def test_round_trip_without_actions(tmp_path):
    structure = make_structure(n_states=2, n_actions=0)
    loaded = CausalStructure.load(structure.save(tmp_path / "s.json"))
    assert loaded.shape == (2, 2)
    np.testing.assert_array_equal(loaded.mask, structure.mask)


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda d: d.update(format="something-else"), "not a focus-rs causal structure"),
        (lambda d: d.update(format_version=99), "format_version"),
        (lambda d: d.pop("mask"), "missing field"),
        (lambda d: d.update(pvalues=d["pvalues"][:-1]), "pvalues must have shape"),
        (lambda d: d["pvalues"][0].__setitem__(0, 1.5), "probabilities"),
        (lambda d: d["mask"][0].__setitem__(0, 1), "mask must hold booleans"),
        (lambda d: d.update(input_names=["x"]), "input names"),
        (lambda d: d.update(threshold=2.0), "threshold"),
        (lambda d: d.update(edge_frequency=[[2.0] * 3] * 4), "edge_frequency"),
        (lambda d: d.update(options=[1, 2]), "options"),
    ],
)
def test_load_rejects_corrupted_files(tmp_path, corrupt, message):
    path = make_structure().save(tmp_path / "s.json")
    data = json.loads(open(path).read())
    corrupt(data)
    (tmp_path / "s.json").write_text(json.dumps(data))
    with pytest.raises(InvalidInputError, match=message):
        CausalStructure.load(path)


def test_load_rejects_non_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(InvalidInputError, match="not valid JSON"):
        CausalStructure.load(path)


def test_accuracy():
    structure = make_structure()
    assert structure.accuracy(structure.mask) == 1.0
    assert structure.accuracy(~structure.mask) == 0.0
    flipped = structure.mask.copy()
    flipped[0, 0] = not flipped[0, 0]
    assert structure.accuracy(flipped.astype(int)) == pytest.approx(11 / 12)
    with pytest.raises(InvalidInputError, match=r"shape \(4, 3\)"):
        structure.accuracy(np.ones((3, 3), dtype=bool))
    with pytest.raises(InvalidInputError, match="0/1"):
        structure.accuracy(np.full((4, 3), 2))
    with pytest.raises(TypeError, match="true_mask"):
        structure.accuracy(np.full((4, 3), 0.5))


def test_format_matrix_marks_edges_with_names():
    structure = make_structure()
    text = structure.format_matrix()
    lines = text.splitlines()
    assert lines[0].split() == ["s0'", "s1'", "s2'"]
    assert [line.split()[0] for line in lines[1:5]] == ["s0", "s1", "s2", "a0"]
    assert "".join(lines[1:5]).count("*") == structure.n_edges
    assert lines[5].startswith("* = edge (5 of 12)")


def test_plot_writes_a_png_with_custom_names(tmp_path):
    structure = make_structure()
    path = structure.plot(tmp_path / "structure.png", names=["x", "y", "heading", "steer"])
    with open(path, "rb") as handle:
        assert handle.read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="names"):
        structure.plot(tmp_path / "bad.png", names=["x", "y"])
