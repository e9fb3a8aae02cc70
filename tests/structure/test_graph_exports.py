"""Graph exports of `CausalStructure`: pandas, networkx, Tigramite arrays, edge list, text matrix, figures."""

import re
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import focus_rs
from focus_rs import CausalStructure, InvalidInputError, InvalidOptionError
from focus_rs.graph import env_variable_names, mark_mask_errors

CAR_NAMES = ["d", "v", "v_x", "v_y", "p_x", "p_y", "a"]


def _structure(names=None, sweeps=1):
    """A 3-state, 1-action structure with known p-values (edges where p <= 0.01)."""
    pvalues = np.array(
        [
            [1e-9, 0.5, 0.2],
            [0.3, 2e-5, 0.9],
            [0.04, 0.7, 1e-3],
            [0.6, 5e-4, 0.8],
        ]
    )
    mask = pvalues <= 0.01
    return CausalStructure(
        pvalues=pvalues,
        mask=mask,
        threshold=0.01,
        edge_frequency=mask.astype(float) if sweeps == 1 else np.where(mask, 0.75, 0.25),
        statistics=-np.log(pvalues),
        repeat_pvalues=np.repeat(pvalues[None], sweeps, axis=0),
        repeat_thresholds=[0.01] * sweeps,
        input_names=names or ["s0", "s1", "s2", "a0"],
        target_names=[f"{n}'" for n in (names or ["s0", "s1", "s2"])[:3]],
        n_states=3,
        n_actions=1,
        n_samples=500,
        samples_per_sweep=500,
        sweeps=sweeps,
        options={"threshold": "alpha=0.01"},
        version="test",
    )


def test_to_pandas_matrices_and_edge_table():
    pd = pytest.importorskip("pandas", reason="needs pandas (the `graph` extra), which scripts/test.sh installs")
    structure = _structure()
    frame = structure.to_pandas()
    assert list(frame.index) == ["s0", "s1", "s2", "a0"]
    assert list(frame.columns) == ["s0'", "s1'", "s2'"]
    np.testing.assert_array_equal(frame.to_numpy(), structure.pvalues)
    assert frame.loc["a0", "s1'"] == 5e-4
    mask = structure.to_pandas("mask")
    assert mask.dtypes.map(pd.api.types.is_bool_dtype).all()
    np.testing.assert_array_equal(mask.to_numpy(), structure.mask)
    # The DataFrame is a copy: editing it leaves the structure alone.
    frame.iloc[0, 0] = 0.99
    assert structure.pvalues[0, 0] == 1e-9
    edges = structure.to_pandas("edges")
    assert len(edges) == structure.mask.size
    assert list(edges.columns) == ["source", "target", "pvalue", "frequency", "statistic", "edge"]
    assert edges["pvalue"].is_monotonic_increasing
    assert edges["edge"].sum() == structure.n_edges
    assert edges.iloc[0][["source", "target"]].tolist() == ["s0", "s0'"]
    with pytest.raises(ValueError, match="values must be one of"):
        structure.to_pandas("pvalue")  # type: ignore[arg-type]


def test_to_networkx_edges_and_attributes():
    nx = pytest.importorskip("networkx", reason="needs networkx (the `graph` extra), which scripts/test.sh installs")
    structure = _structure(sweeps=3)
    graph = structure.to_networkx()
    assert isinstance(graph, nx.DiGraph)
    expected = {("s0", "s0'"), ("s1", "s1'"), ("s2", "s2'"), ("a0", "s1'")}
    assert set(graph.edges) == expected
    assert graph.edges["a0", "s1'"]["pvalue"] == 5e-4
    assert graph.edges["a0", "s1'"]["frequency"] == 0.75
    assert graph.nodes["a0"] == {"time": "t", "kind": "action"}
    assert graph.nodes["s2'"] == {"time": "t+1", "kind": "state"}
    assert graph.number_of_nodes() == 4 + 3
    full = structure.to_networkx(include_non_edges=True)
    assert full.number_of_edges() == structure.mask.size
    assert sum(1 for *_, kept in full.edges(data="edge") if kept) == structure.n_edges


def test_to_tigramite_arrays():
    structure = _structure()
    arrays = structure.to_tigramite()
    graph, p_matrix = arrays["graph"], arrays["p_matrix"]
    assert graph.shape == p_matrix.shape == arrays["val_matrix"].shape == (4, 4, 2)
    assert arrays["var_names"] == ["s0", "s1", "s2", "a0"]
    links = {(i, j) for i, j in zip(*np.nonzero(graph[:, :, 1] == "-->"))}
    assert links == {(0, 0), (1, 1), (2, 2), (3, 1)}
    assert set(np.unique(graph)) == {"", "-->"}
    assert np.all(graph[:, :, 0] == "")
    np.testing.assert_array_equal(p_matrix[:, :3, 1], structure.pvalues)
    assert np.all(p_matrix[:, 3, :] == 1.0)  # nothing points into the action


def test_str_is_an_edge_list_and_repr_is_unchanged():
    structure = _structure(sweeps=3)
    text = str(structure)
    lines = text.splitlines()
    assert lines[0] == repr(structure)
    assert repr(structure) == "CausalStructure(4 inputs x 3 targets, 4 edges, p* = 0.01, n = 500)"
    edge_lines = lines[1:]
    assert len(edge_lines) == structure.n_edges
    assert edge_lines[0].split() == ["s0", "->", "s0'", "p", "=", "1.00e-09", "kept", "in", "75%", "of", "3", "sweeps"]
    assert [line.split()[0] for line in edge_lines] == ["s0", "s1", "a0", "s2"]  # by p-value
    empty = _structure()
    empty.mask[:] = False
    assert str(empty).splitlines()[1].strip() == "(no edges)"


def _column_ends(line, names):
    return [line.index(name) + len(name) for name in names]


@pytest.mark.parametrize(
    "names",
    [None, ["x", "theta_dot_of_the_pole", "v", "steering_command"], ["a_very_long_state_name", "b", "c", "u"]],
)
def test_format_matrix_columns_align_for_any_name_length(names):
    structure = _structure(names)
    for values in ("pvalues", "edge_frequency"):
        lines = structure.format_matrix(values=values).splitlines()
        header, rows = lines[0], lines[1:5]
        header_ends = _column_ends(header, structure.target_names)
        number = r"\d\.\d\de[+-]\d\d" if values == "pvalues" else r"\d\.\d\d"
        for name, row in zip(structure.input_names, rows):
            assert row.startswith(name)
            ends = [match.end() for match in re.finditer(number, row)]
            assert ends == header_ends, (header, row)
            marks = [row[end] == "*" if end < len(row) else False for end in ends]
            assert marks == list(structure.mask[structure.input_names.index(name)])
    with pytest.raises(InvalidOptionError):
        structure.format_matrix(values="mask")  # type: ignore[arg-type]


def test_env_variable_names_of_the_shipped_envs():
    pytest.importorskip("gymnasium", reason="needs gymnasium (the `rl` extra), which scripts/test.sh installs")
    assert env_variable_names("car") == CAR_NAMES
    assert env_variable_names("focus_rs/CarDriving-v0") == CAR_NAMES
    assert env_variable_names("pendulum") == ["x", "theta", "x_dot", "theta_dot", "a"]
    assert env_variable_names("car", n_inputs=7) == CAR_NAMES
    assert env_variable_names("car", n_inputs=4) is None  # data whose shape does not fit the env
    assert env_variable_names("Hopper-v5") is None
    assert env_variable_names(None) is None


def test_with_names_renames_a_copy():
    structure = _structure()
    named = structure.with_names(["x", "theta", "omega", "force"])
    assert named.input_names == ["x", "theta", "omega", "force"]
    assert named.target_names == ["x'", "theta'", "omega'"]
    np.testing.assert_array_equal(named.pvalues, structure.pvalues)
    assert structure.input_names == ["s0", "s1", "s2", "a0"]
    assert "force -> theta'" in str(named)
    with pytest.raises(InvalidOptionError, match="one entry per state then per action"):
        structure.with_names(["x", "y"])


def test_discovered_car_structure_shown_with_the_env_names():
    """The path a run takes: discover on car-shaped data, then name it after the env."""
    pytest.importorskip("gymnasium", reason="needs gymnasium (the `rl` extra), which scripts/test.sh installs")
    rng = np.random.default_rng(0)
    states = rng.normal(size=(300, 6))
    actions = rng.normal(size=(300, 1))
    next_states = states + 0.1 * rng.normal(size=(300, 6))
    next_states[:, 0] += actions[:, 0]
    structure = focus_rs.discover_structure(
        states, actions, next_states, test="fisherz", names=env_variable_names("car"), seed=0
    )
    assert structure.input_names == CAR_NAMES
    assert ["a", "->", "d'"] in [line.split()[:3] for line in str(structure).splitlines()[1:]]
    assert "s0" not in structure.format_matrix()


def test_plot_marks_false_and_missing_edges(tmp_path):
    pytest.importorskip("matplotlib", reason="needs matplotlib (a core dependency), which scripts/test.sh installs")
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    structure = _structure()
    truth = structure.mask.copy()
    truth[3, 1] = False  # a0 -> s1' is a false edge
    truth[2, 0] = True  # s2 -> s0' is missing
    truth[0, 2] = True  # s0 -> s2' is missing
    figure = Figure()
    axes = figure.subplots()
    axes.imshow(structure.mask.astype(float))
    assert mark_mask_errors(axes, structure.mask, truth) == (1, 2)
    outlines = [patch for patch in axes.patches if isinstance(patch, Rectangle)]
    assert sorted((round(p.get_x() + 0.45), round(p.get_y() + 0.45)) for p in outlines) == [(0, 2), (1, 3), (2, 0)]
    assert "1 false, 2 missing" in axes.get_title()
    path = structure.plot(tmp_path / "structure.png", true_mask=truth)
    assert Path(path).stat().st_size > 0
    with pytest.raises(InvalidInputError, match="true_mask must have shape"):
        structure.plot(tmp_path / "bad.png", true_mask=np.ones((3, 3), dtype=bool))
    assert not (tmp_path / "bad.png").exists()


def test_missing_optional_library_gives_an_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # makes `import pandas` fail
    monkeypatch.setitem(sys.modules, "networkx", None)
    with pytest.raises(ImportError, match=r"to_pandas needs pandas.*focus-rs\[graph\]"):
        _structure().to_pandas()
    with pytest.raises(ImportError, match=r"to_networkx needs networkx"):
        _structure().to_networkx()


def test_mypy_catches_a_mistyped_option(tmp_path, run_mypy):
    script = tmp_path / "user.py"
    script.write_text(
        textwrap.dedent("""
        import focus_rs

        def show(structure: focus_rs.CausalStructure) -> None:
            print(structure.format_matrix(values="edge_frequency"))
            print(structure.to_pandas("pvalue"))
    """)
    )
    result = run_mypy(script)
    errors = [line for line in result.stdout.splitlines() if ": error:" in line]
    assert len(errors) == 1 and "user.py:6:" in errors[0] and "Literal['pvalue']" in errors[0], result.stdout
