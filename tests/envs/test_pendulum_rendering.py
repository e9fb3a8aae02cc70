"""Headless rendering of InvertedPendulum-v5, each backend in a fresh interpreter.

MuJoCo fixes its OpenGL platform at import, so every case runs in a subprocess with its own
MUJOCO_GL. A backend either renders a real frame or fails with the package's clear message; it
never fails in another way.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SCRIPT = """
from focus_rs.envs import make_env
from focus_rs.envs.rendering import HeadlessRenderingError
try:
    env = make_env("pendulum", render_mode="rgb_array", width=64, height=48)
except HeadlessRenderingError as exc:
    print("CLEAR-ERROR", exc)
else:
    env.reset(seed=0)
    frame = env.render()
    print("FRAME", frame.shape, frame.dtype, float(frame.std()) > 1.0)
"""


def _run(backend: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    if backend is not None:
        env["MUJOCO_GL"] = backend
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.parametrize("backend", [None, "egl", "osmesa", "glfw"])
def test_render_frame_or_clear_error(backend: str | None) -> None:
    out = _run(backend)
    if "FRAME" in out:
        assert "(48, 64, 3) uint8 True" in out
    else:
        assert "CLEAR-ERROR" in out and "MUJOCO_GL=" in out and "needs" in out, out
        if backend is None:
            assert "MUJOCO_GL='egl'" in out  # the default backend when none was set
