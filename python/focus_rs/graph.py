"""Exports of a learned `CausalStructure` to the data types of the causal-discovery ecosystem.

A structure is a two-layer (time-sliced) graph: inputs at time t (states, then actions) point to
states at time t+1. The exports keep that reading:

- `to_pandas`: one matrix (p-values, mask, edge frequencies or statistics) as a DataFrame indexed
  by input names with the target names as columns, or the long edge table (one row per tested pair).
- `to_networkx`: a `networkx.DiGraph` whose nodes are the inputs at t and the states at t+1 (node
  attributes `time`, `kind`), with one edge per kept pair carrying `pvalue`, `frequency` and
  `statistic`.
- `to_tigramite`: the lagged-graph arrays of Tigramite (`graph`, `p_matrix`, `val_matrix` of shape
  (N, N, 2) over the N = n_s + n_a variables, lag 1 holding the learned links as "-->"), which
  `tigramite.plotting.plot_time_series_graph` draws directly. Actions have no t+1 column in the
  structure, so links into an action are never set and their p-value is 1 (untested).
- `edge_lines`: the text edge list that `str(structure)` prints.

pandas and networkx are optional (the `graph` extra); each is imported when its export is called.
`env_variable_names` gives the state and action names of the environments shipped with focus-rs.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    import networkx
    import pandas

    from focus_rs.structure import CausalStructure

__all__ = [
    "MatrixName",
    "edge_lines",
    "env_variable_names",
    "format_matrix_text",
    "mark_mask_errors",
    "to_networkx",
    "to_pandas",
    "to_tigramite",
]

MatrixName = Literal["pvalues", "mask", "edge_frequency", "statistics", "edges"]
_MATRIX_NAMES = ("pvalues", "mask", "edge_frequency", "statistics", "edges")


def _optional_import(module: str, export: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"{export} needs {module}, which is not installed; install it with "
            f"`pip install {module}` or `pip install 'focus-rs[graph]'`"
        ) from exc


def env_variable_names(env: str | None, n_inputs: int | None = None) -> list[str] | None:
    """State then action names of a shipped environment ("car", "pendulum" or their ids).

    None for any other environment, when the environment package (gymnasium) is not installed, or
    when `n_inputs` is given and differs from the env's n_s + n_a (data that only claims to come
    from the env), so callers fall back to the generic s0.., a0.. names.
    """
    names = _shipped_env_names(env)
    if names is None or (n_inputs is not None and len(names) != n_inputs):
        return None
    return names


def _shipped_env_names(env: str | None) -> list[str] | None:
    if env is None:
        return None
    try:
        from focus_rs.envs import PENDULUM_ENV_ID, resolve_env_id
        from focus_rs.envs.registration import CAR_ENV_ID
    except ImportError:
        return None
    try:
        env_id = resolve_env_id(env)
    except (TypeError, ValueError):
        return None
    try:
        if env_id == CAR_ENV_ID:
            from focus_rs.envs.car_driving import ACTION_NAMES, STATE_NAMES

            return [*STATE_NAMES, *ACTION_NAMES]
        if env_id == PENDULUM_ENV_ID:
            from focus_rs.envs.masks import PENDULUM_INPUT_NAMES

            return list(PENDULUM_INPUT_NAMES)
    except ImportError:
        return None
    return None


def to_pandas(structure: CausalStructure, values: MatrixName = "pvalues") -> pandas.DataFrame:
    """A matrix of `structure` as a DataFrame (rows: inputs at t, columns: states at t+1).

    values: "pvalues", "mask" (bool), "edge_frequency", "statistics", or "edges" for the long
    table with columns source, target, pvalue, frequency, statistic, edge (one row per pair,
    sorted by p-value).
    """
    if values not in _MATRIX_NAMES:
        raise ValueError(f"values must be one of {list(_MATRIX_NAMES)}, got {values!r}")
    pd = _optional_import("pandas", "CausalStructure.to_pandas")
    if values == "edges":
        rows = [
            {
                "source": structure.input_names[i],
                "target": structure.target_names[j],
                "pvalue": float(structure.pvalues[i, j]),
                "frequency": float(structure.edge_frequency[i, j]),
                "statistic": float(structure.statistics[i, j]),
                "edge": bool(structure.mask[i, j]),
            }
            for i in range(structure.shape[0])
            for j in range(structure.shape[1])
        ]
        table = pd.DataFrame(rows, columns=["source", "target", "pvalue", "frequency", "statistic", "edge"])
        return table.sort_values(["pvalue", "source", "target"], kind="stable").reset_index(drop=True)
    matrix = getattr(structure, values)
    frame = pd.DataFrame(
        np.array(matrix, copy=True),
        index=pd.Index(structure.input_names, name="input (t)"),
        columns=pd.Index(structure.target_names, name="state (t+1)"),
    )
    return frame


def to_networkx(structure: CausalStructure, *, include_non_edges: bool = False) -> networkx.DiGraph:
    """A DiGraph: nodes are inputs at t and states at t+1; one edge per kept (input, state) pair.

    Node attributes: `time` ("t" or "t+1"), `kind` ("state" or "action"). Edge attributes:
    `pvalue`, `frequency` (share of subsample sweeps that kept it), `statistic`, `edge` (True).
    include_non_edges: also add the tested pairs the mask dropped, with `edge` False.
    """
    nx = _optional_import("networkx", "CausalStructure.to_networkx")
    graph = nx.DiGraph(threshold=structure.threshold, n_samples=structure.n_samples)
    for k, name in enumerate(structure.input_names):
        graph.add_node(name, time="t", kind="state" if k < structure.n_states else "action")
    for name in structure.target_names:
        graph.add_node(name, time="t+1", kind="state")
    for i, source in enumerate(structure.input_names):
        for j, target in enumerate(structure.target_names):
            kept = bool(structure.mask[i, j])
            if kept or include_non_edges:
                graph.add_edge(
                    source,
                    target,
                    pvalue=float(structure.pvalues[i, j]),
                    frequency=float(structure.edge_frequency[i, j]),
                    statistic=float(structure.statistics[i, j]),
                    edge=kept,
                )
    return graph


def to_tigramite(structure: CausalStructure) -> dict[str, Any]:
    """Tigramite's lagged-graph arrays over the N = n_s + n_a variables, lags 0 and 1.

    Returns {"graph": str array (N, N, 2), "p_matrix": (N, N, 2), "val_matrix": (N, N, 2),
    "var_names": N names}: graph[i, j, 1] == "-->" where variable i at t causes state j at t+1,
    "" elsewhere; lag 0 is empty (the structure tests no contemporaneous links). p_matrix holds the
    p-values at lag 1 and 1 where nothing was tested; val_matrix the test statistics (0 untested).
    """
    n_inputs, n_states = structure.shape
    graph = np.full((n_inputs, n_inputs, 2), "", dtype="<U3")
    p_matrix = np.ones((n_inputs, n_inputs, 2))
    val_matrix = np.zeros((n_inputs, n_inputs, 2))
    graph[:, :n_states, 1] = np.where(structure.mask, "-->", "")
    p_matrix[:, :n_states, 1] = structure.pvalues
    val_matrix[:, :n_states, 1] = structure.statistics
    return {
        "graph": graph,
        "p_matrix": p_matrix,
        "val_matrix": val_matrix,
        "var_names": list(structure.input_names),
    }


def edge_lines(structure: CausalStructure) -> list[str]:
    """One aligned line per edge ("source -> target  p = ...  kept in ... of sweeps"), by p-value."""
    pairs = [(i, j) for i in range(structure.shape[0]) for j in range(structure.shape[1]) if structure.mask[i, j]]
    pairs.sort(key=lambda ij: (structure.pvalues[ij], ij))
    if not pairs:
        return ["(no edges)"]
    source_width = max(len(structure.input_names[i]) for i, _ in pairs)
    target_width = max(len(structure.target_names[j]) for _, j in pairs)
    lines = []
    for i, j in pairs:
        line = (
            f"{structure.input_names[i].ljust(source_width)} -> {structure.target_names[j].ljust(target_width)}"
            f"  p = {structure.pvalues[i, j]:.2e}"
        )
        if structure.sweeps > 1:
            line += f"  kept in {structure.edge_frequency[i, j]:.0%} of {structure.sweeps} sweeps"
        lines.append(line)
    return lines


def format_matrix_text(
    input_names: Sequence[str],
    target_names: Sequence[str],
    cells: Sequence[Sequence[str]],
    marks: np.ndarray,
) -> list[str]:
    """Rows of a labelled text matrix, every column as wide as its widest entry.

    A cell is its text followed by a one-character mark ("*" where `marks` is set); a column header
    ends where the numbers of that column end, so the marks hang to the right of both.
    """
    row_width = max(len(name) for name in input_names)
    widths = [max(len(target_names[j]), *(len(row[j]) for row in cells)) for j in range(len(target_names))]
    gap = "  "
    header = " " * row_width + "".join(
        gap + name.rjust(width) + " " for name, width in zip(target_names, widths, strict=True)
    )
    lines = [header.rstrip()]
    for i, name in enumerate(input_names):
        row = name.ljust(row_width) + "".join(
            gap + cells[i][j].rjust(widths[j]) + ("*" if marks[i, j] else " ") for j in range(len(target_names))
        )
        lines.append(row.rstrip())
    return lines


def mark_mask_errors(axes: Any, mask: np.ndarray, true_mask: np.ndarray) -> tuple[int, int]:
    """Outline false edges (in `mask`, not in `true_mask`) in red and missing ones in orange.

    Draws on a matplotlib Axes showing the mask as an image (cell (i, j) centred at x = j, y = i),
    adds a legend and the counts to the title. Returns (false edges, missing edges).
    """
    from matplotlib.patches import Patch, Rectangle

    false_edges = mask & ~true_mask
    missing_edges = ~mask & true_mask
    styles: dict[str, tuple[np.ndarray, str, Literal["solid", "dashed"]]] = {
        "false edge": (false_edges, "tab:red", "solid"),
        "missing edge": (missing_edges, "tab:orange", "dashed"),
    }
    for cells, colour, line_style in styles.values():
        for i, j in zip(*np.nonzero(cells), strict=True):
            axes.add_patch(
                Rectangle(
                    (j - 0.45, i - 0.45),
                    0.9,
                    0.9,
                    fill=False,
                    edgecolor=colour,
                    linewidth=2.2,
                    linestyle=line_style,
                )
            )
    handles = [
        Patch(facecolor="none", edgecolor=colour, linestyle=line_style, linewidth=2, label=label)
        for label, (_, colour, line_style) in styles.items()
    ]
    axes.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    n_false, n_missing = int(false_edges.sum()), int(missing_edges.sum())
    accuracy = float(np.mean(mask == true_mask))
    axes.set_title(f"{axes.get_title()}\n{n_false} false, {n_missing} missing; accuracy {accuracy:.1%}")
    return n_false, n_missing
