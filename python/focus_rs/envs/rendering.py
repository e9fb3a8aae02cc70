"""Headless rendering of InvertedPendulum-v5 (MuJoCo's OpenGL renderer, default MUJOCO_GL=egl).

MuJoCo picks its OpenGL platform from the MUJOCO_GL environment variable when ``mujoco`` is first
imported (it also sets PYOPENGL_PLATFORM), so the variable must be set before that import to take
effect; :func:`make_pendulum_render_env` sets it to "egl" if unset and says so in its error when
the backend cannot create a context. Measured on the development machine (no GPU, Mesa
libEGL present): egl works (Mesa software rendering); osmesa fails (no libOSMesa); glfw fails (no
display).
"""

from __future__ import annotations

import os
import sys
from typing import Any

PENDULUM_ENV_ID = "InvertedPendulum-v5"
DEFAULT_MUJOCO_GL = "egl"
HEADLESS_BACKENDS = ("egl", "osmesa")


class HeadlessRenderingError(RuntimeError):
    """No usable headless OpenGL backend for MuJoCo on this machine."""


def _install_hint(backend: str) -> str:
    if backend == "egl":
        return "an EGL driver (an NVIDIA driver, or Mesa: apt-get install libegl1 libgl1-mesa-dri)"
    if backend == "osmesa":
        return "OSMesa (apt-get install libosmesa6) and PyOpenGL"
    return "a display for glfw, or a headless backend: MUJOCO_GL=egl (EGL driver) or MUJOCO_GL=osmesa (libosmesa6)"


def make_pendulum_render_env(render_mode: str = "rgb_array", **kwargs: Any):
    """``gymnasium.make("InvertedPendulum-v5", render_mode=...)`` with a checked headless backend.

    Sets MUJOCO_GL (and PYOPENGL_PLATFORM for egl/osmesa) to "egl" when unset, then renders
    one frame of the unreset model to check the backend; raises :class:`HeadlessRenderingError`
    naming the backend and what to install if that fails.
    """
    import gymnasium

    if render_mode not in ("rgb_array", "depth_array", "rgbd_tuple", "human"):
        raise ValueError(
            f"render_mode must be one of 'rgb_array', 'depth_array', 'rgbd_tuple', 'human', got {render_mode!r}"
        )
    backend_was_set = "MUJOCO_GL" in os.environ
    backend = os.environ.setdefault("MUJOCO_GL", DEFAULT_MUJOCO_GL).lower()
    if backend in HEADLESS_BACKENDS:
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    late = "mujoco" in sys.modules and not backend_was_set
    env = None
    try:
        # Building the env already imports the GL platform (osmesa fails here); rendering creates the context.
        env = gymnasium.make(PENDULUM_ENV_ID, render_mode=render_mode, **kwargs)
        # Render through the unwrapped env: the order-enforcing wrapper forbids render before reset.
        frame = env.unwrapped.render()
    except (TypeError, ValueError):  # bad make() arguments are the caller's error, not the GL stack's
        if env is not None:
            env.close()
        raise
    except Exception as exc:  # the GL stack raises many types (FatalError, AttributeError, ImportError)
        if env is not None:
            env.close()
        note = (
            " (MUJOCO_GL was set by focus_rs after mujoco had been imported;"
            " set it in the shell before starting Python)"
            if late
            else ""
        )
        raise HeadlessRenderingError(
            f"cannot render {PENDULUM_ENV_ID} headlessly with MUJOCO_GL={backend!r}{note}: "
            f"{type(exc).__name__}: {exc}. "
            f"This needs {_install_hint(backend)}; or pick another backend with MUJOCO_GL=egl|osmesa."
        ) from exc
    if render_mode == "rgb_array" and (frame is None or getattr(frame, "ndim", 0) != 3):
        env.close()
        raise HeadlessRenderingError(
            f"MUJOCO_GL={backend!r} returned no RGB frame for {PENDULUM_ENV_ID}: got {type(frame).__name__}"
        )
    return env
