"""Headless rendering of InvertedPendulum-v5, each backend in a fresh interpreter.

MuJoCo fixes its OpenGL platform at import, so every case runs in a subprocess with its own
MUJOCO_GL. A backend either renders real frames or fails with the package's clear message; it
never fails in another way. Real frames: not blank or flat, a different state gives a visibly
different picture, and the same state the same picture.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# (cart position, pole angle) of the frames, zero velocities; the first state comes back at the end.
STATES = [(0.0, 0.0), (0.0, 0.5), (0.5, -0.5), (0.0, 0.0)]
SAME = [(0, 3)]
DIFFERENT = [(0, 1), (0, 2), (1, 2)]

SCRIPT = f"""
import sys
import numpy as np
from focus_rs.envs import make_env
from focus_rs.envs.rendering import HeadlessRenderingError
try:
    env = make_env("pendulum", render_mode="rgb_array", width=64, height=48)
except HeadlessRenderingError as exc:
    print("CLEAR-ERROR", exc)
else:
    env.reset(seed=0)
    frames = []
    for cart, angle in {STATES}:
        env.unwrapped.set_state(np.array([cart, angle]), np.zeros(2))
        frames.append(env.render().copy())
    np.save(sys.argv[1], np.stack(frames))
    print("FRAMES")
"""


def rendering_problems(frames: np.ndarray) -> list[str]:
    """What is wrong with frames that should show STATES (empty: nothing)."""
    problems = []
    if frames.shape != (len(STATES), 48, 64, 3) or frames.dtype != np.uint8:
        return [f"frames of shape {frames.shape} and dtype {frames.dtype}, expected ({len(STATES)}, 48, 64, 3) uint8"]
    values = frames.astype(np.int16)
    for k, frame in enumerate(values):
        if frame.std() <= 1.0:  # a blank or one-colour image
            problems.append(f"frame {k} is flat (std {frame.std():.2f})")
    for a, b in DIFFERENT:
        # Measured: tilting the pole alone changes about 3% of the pixels by more than 30 levels.
        changed = float((np.abs(values[a] - values[b]).max(axis=-1) > 30).mean())
        if changed < 0.01:
            problems.append(f"states {STATES[a]} and {STATES[b]} render alike ({100 * changed:.2f}% of pixels differ)")
    for a, b in SAME:
        if not np.array_equal(values[a], values[b]):
            problems.append(f"state {STATES[a]} rendered twice gives two pictures")
    return problems


def _run(backend: str | None, frames_path: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    if backend is not None:
        env["MUJOCO_GL"] = backend
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(frames_path)], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.parametrize("backend", [None, "egl", "osmesa", "glfw"])
def test_render_frames_or_clear_error(backend: str | None, tmp_path) -> None:
    frames_path = tmp_path / "frames.npy"
    out = _run(backend, frames_path)
    if "FRAMES" in out:
        assert rendering_problems(np.load(frames_path)) == []
    else:
        assert "CLEAR-ERROR" in out and "MUJOCO_GL=" in out and "needs" in out, out
        if backend is None:
            assert "MUJOCO_GL='egl'" in out  # the default backend when none was set


def test_the_frame_check_fails_when_nothing_renders() -> None:
    rng = np.random.default_rng(0)
    scene = rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    moved = np.roll(scene, 8, axis=1)
    other = np.roll(scene, 16, axis=0)
    assert rendering_problems(np.stack([scene, moved, other, scene])) == []
    blank = np.zeros((len(STATES), 48, 64, 3), dtype=np.uint8)
    assert any("flat" in p for p in rendering_problems(blank))
    grey = np.full_like(blank, 128)
    assert any("flat" in p for p in rendering_problems(grey))
    frozen = np.stack([scene] * len(STATES))  # a picture that ignores the state
    assert any("render alike" in p for p in rendering_problems(frozen))
    noise = rng.integers(0, 256, size=blank.shape, dtype=np.uint8)  # a different picture every call
    assert any("two pictures" in p for p in rendering_problems(noise))
    assert rendering_problems(np.stack([scene] * 3)) != []  # a frame missing
