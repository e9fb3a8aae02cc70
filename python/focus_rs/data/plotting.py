"""Data-density heat maps (the paper's appendix figure): car positions, pendulum cart vs pole angle."""

from __future__ import annotations

import io
import os
from pathlib import Path

from focus_rs.data.dataset import TransitionDataset

# (x column, y column, x label, y label) per env id; the pendulum observation is
# (cart position, pole angle, cart velocity, pole angular velocity).
_DENSITY_AXES = {
    "focus_rs/CarDriving-v0": (4, 5, "position x", "position y"),
    "InvertedPendulum-v5": (0, 1, "cart position", "pole angle (rad)"),
}


def density_axes(env_id: str | None) -> tuple[int, int, str, str]:
    """Observation columns and labels of the heat map for `env_id` (columns 0 and 1 otherwise)."""
    return _DENSITY_AXES.get(env_id or "", (0, 1, "observation[0]", "observation[1]"))


def plot_density(ds: TransitionDataset, path: str | os.PathLike[str], bins: int = 60, title: str | None = None) -> Path:
    """2-D histogram (log colour scale) of the dataset's observations, written atomically as an image.

    Draws on its own `Figure` with an Agg canvas, so the caller's pyplot state and backend (an
    interactive session, a notebook) are left as they were.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    from focus_rs.utils.checkpoint import atomic_write_bytes

    if len(ds) == 0:
        raise ValueError("cannot plot the density of an empty dataset")
    xi, yi, xlabel, ylabel = density_axes(ds.metadata.get("env_id"))
    if max(xi, yi) >= ds.obs_dim:
        raise ValueError(f"observations have {ds.obs_dim} columns; the density plot needs columns {xi} and {yi}")
    x, y = ds.observations[:, xi], ds.observations[:, yi]
    fig = Figure(figsize=(5, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    counts, _, _, image = ax.hist2d(x, y, bins=bins, norm=LogNorm(), cmap="viridis")
    fig.colorbar(image, ax=ax, label="transitions")
    env_id = ds.metadata.get("env_id")
    if env_id == "focus_rs/CarDriving-v0":
        ax.plot([0.0], [0.0], "w^", ms=7, label="start")
        ax.plot([6.0], [6.0], "r*", ms=12, label="goal")
        ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title or f"{ds.metadata.get('kind', 'dataset')} ({len(ds)} transitions)")
    fig.tight_layout()
    out = Path(path)
    suffix = out.suffix.lstrip(".").lower() or "png"
    buffer = io.BytesIO()
    fig.savefig(buffer, format=suffix)
    return atomic_write_bytes(buffer.getvalue(), out)
