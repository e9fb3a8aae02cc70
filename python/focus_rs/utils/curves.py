"""Learning curves: the one CSV writer and the one figure for `train`, `sac` and the demo.

The figure is drawn on a `matplotlib.figure.Figure` (no pyplot), so the caller's backend is left
as it is, and written atomically.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from focus_rs.utils.io import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def write_curve_csv(
    rows: Sequence[Mapping[str, float]], path: str | os.PathLike[str], columns: Sequence[str] | None = None
) -> None:
    """One row per evaluation, atomically; `columns` fixes the header (else the keys in order of appearance)."""
    if columns is None:
        names: list[str] = []
        for row in rows:
            names += [key for key in row if key not in names]
        columns = names
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: row.get(key, "") for key in columns})
    atomic_write_bytes(text.getvalue().encode(), path)


def _to_score(low: float, high: float) -> Callable[[Any], Any]:
    return lambda returns: 100.0 * (returns - low) / (high - low)


def _from_score(low: float, high: float) -> Callable[[Any], Any]:
    return lambda score: low + score * (high - low) / 100.0


def learning_curve_figure(
    curves: Mapping[str, Sequence[Mapping[str, float]]],
    title: str,
    references: tuple[float, float] | None = None,
    *,
    x_key: str = "steps",
    x_label: str = "SAC gradient steps",
    eval_episodes: int | None = None,
) -> Figure:
    """Mean evaluation return (+- std band) against `x_key`, one line per named run.

    With `references` (random, expert) dashed lines mark the two reference returns and the right
    axis shows the normalised score. The y axis names `eval_episodes`, the episodes behind each point.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=110)
    ax = fig.subplots()
    for name, rows in curves.items():
        if not rows:
            continue
        steps = np.array([r[x_key] for r in rows], dtype=float)
        mean = np.array([r["eval_return_mean"] for r in rows], dtype=float)
        std = np.array([r["eval_return_std"] for r in rows], dtype=float)
        ax.plot(steps, mean, marker="o", ms=3, label=name)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    if references is not None:
        low, high = references
        ax.axhline(low, color="grey", ls="--", lw=1, label="random policy")
        ax.axhline(high, color="k", ls=":", lw=1, label="expert")
        ax.secondary_yaxis(
            "right",
            functions=(_to_score(low, high), _from_score(low, high)),
        ).set_ylabel("normalised score")
    episodes = "" if eval_episodes is None else f"{eval_episodes} episode{'s' if eval_episodes != 1 else ''}, "
    ax.set_xlabel(x_label)
    ax.set_ylabel(f"evaluation return ({episodes}deterministic)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def plot_learning_curves(
    curves: Mapping[str, Sequence[Mapping[str, float]]],
    path: str | os.PathLike[str],
    title: str,
    references: tuple[float, float] | None = None,
    *,
    x_key: str = "steps",
    x_label: str = "SAC gradient steps",
    eval_episodes: int | None = None,
) -> None:
    """`learning_curve_figure` as a PNG at `path`, written atomically."""
    fig = learning_curve_figure(curves, title, references, x_key=x_key, x_label=x_label, eval_episodes=eval_episodes)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    atomic_write_bytes(buffer.getvalue(), path)
