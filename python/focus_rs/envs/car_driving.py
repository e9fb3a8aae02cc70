"""Toy Car Driving (version car-v0 of the environment, as this module defines it) as a Gymnasium environment.

State s = (d, v, v_x, v_y, p_x, p_y): heading, speed, velocity on x and y, position on x and y.
Action a in [-1, 1]: the steering command. Every number below defines car-v0; change them
only together with the version (car-v0) and the ground-truth mask.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

SPEC_VERSION = "car-v0"

KAPPA = 0.25  # heading change (rad) per step at full steering
V_MAX = 0.5  # top speed
ALPHA = 0.3  # speed relaxation rate
BETA = 0.6  # fraction of top speed lost at full steering
GOAL = np.array([6.0, 6.0])
_GOAL_X, _GOAL_Y = float(GOAL[0]), float(GOAL[1])
GOAL_RADIUS = 0.6
HORIZON = 100
SIGMA_D = 0.01
SIGMA_V = 0.005
SIGMA_VEL = 0.05
SIGMA_P = 0.01
#: Noise std per state dimension, in state order (d, v, v_x, v_y, p_x, p_y).
NOISE_STD = np.array([SIGMA_D, SIGMA_V, SIGMA_VEL, SIGMA_VEL, SIGMA_P, SIGMA_P])

STATE_NAMES = ("d", "v", "v_x", "v_y", "p_x", "p_y")
ACTION_NAMES = ("a",)
STATE_DIM = 6
ACTION_DIM = 1

#: Ground-truth causal mask of car-v0: rows (d, v, v_x, v_y, p_x, p_y, a) at time t,
#: columns (d', v', v_x', v_y', p_x', p_y'). 14 edges.
TRUE_MASK = np.array(
    [
        [1, 0, 1, 1, 0, 0],
        [0, 1, 1, 1, 0, 0],
        [0, 0, 0, 0, 1, 0],
        [0, 0, 0, 0, 0, 1],
        [0, 0, 0, 0, 1, 0],
        [0, 0, 0, 0, 0, 1],
        [1, 1, 1, 1, 0, 0],
    ],
    dtype=bool,
)
TRUE_MASK.setflags(write=False)


def _as_state_batch(states: Any, name: str) -> np.ndarray:
    arr = np.asarray(states, dtype=np.float64)
    if arr.shape[-1:] != (STATE_DIM,):
        raise ValueError(
            f"{name} must have last dimension {STATE_DIM} (d, v, v_x, v_y, p_x, p_y), got shape {arr.shape}"
        )
    return arr


def transition_mean(states: Any, actions: Any) -> np.ndarray:
    """Noise-free next state: car-v0's dynamics with e_1..e_6 = 0.

    ``states`` has shape (..., 6), ``actions`` shape (..., 1) or (...); actions are clipped to
    [-1, 1] as in the environment. The speed is clipped to [0, V_MAX] like in :func:`transition`.
    """
    return transition(states, actions, np.zeros(np.shape(states), dtype=np.float64))


def transition(states: Any, actions: Any, noise: Any) -> np.ndarray:
    """One step of car-v0's dynamics, vectorised over leading dimensions.

    ``noise`` holds the standard normal draws e_1..e_6 with the shape of ``states``; they are
    scaled by :data:`NOISE_STD` here. Returns the next states, float64, shape of ``states``.
    """
    s = _as_state_batch(states, "states")
    e = np.asarray(noise, dtype=np.float64)
    if e.shape != s.shape:
        raise ValueError(f"noise must have the shape of states {s.shape}, got {e.shape}")
    a = np.asarray(actions, dtype=np.float64)
    if a.shape == s.shape[:-1] + (ACTION_DIM,):
        a = a[..., 0]
    if a.shape != s.shape[:-1]:
        raise ValueError(f"actions must have shape {s.shape[:-1] + (ACTION_DIM,)} to match states, got {a.shape}")
    a = np.clip(a, -1.0, 1.0)
    d, v, v_x, v_y, p_x, p_y = (s[..., k] for k in range(STATE_DIM))
    next_d = d + KAPPA * a + SIGMA_D * e[..., 0]
    next_v = np.clip(v + ALPHA * (V_MAX * (1.0 - BETA * np.abs(a)) - v) + SIGMA_V * e[..., 1], 0.0, V_MAX)
    # The velocity uses the old speed and the new heading (spec: v_x' = v cos d').
    next_vx = v * np.cos(next_d) + SIGMA_VEL * e[..., 2]
    next_vy = v * np.sin(next_d) + SIGMA_VEL * e[..., 3]
    next_px = p_x + v_x + SIGMA_P * e[..., 4]
    next_py = p_y + v_y + SIGMA_P * e[..., 5]
    return np.stack([next_d, next_v, next_vx, next_vy, next_px, next_py], axis=-1)


def goal_distance(states: Any) -> np.ndarray:
    """Euclidean distance of the positions (p_x, p_y) of ``states`` (..., 6) to :data:`GOAL`."""
    s = _as_state_batch(states, "states")
    return np.hypot(s[..., 4] - GOAL[0], s[..., 5] - GOAL[1])


def reward(states: Any, next_states: Any) -> np.ndarray:
    """car-v0's reward: 10 (dist - dist') - 0.5, plus 50 on arrival (dist' < GOAL_RADIUS)."""
    dist = goal_distance(states)
    next_dist = goal_distance(next_states)
    return 10.0 * (dist - next_dist) - 0.5 + np.where(next_dist < GOAL_RADIUS, 50.0, 0.0)


class CarDrivingEnv(gym.Env):
    """Toy Car Driving, spec car-v0.

    Observations are the full float64 state. ``terminated`` is arrival (dist' < GOAL_RADIUS);
    ``truncated`` is set when the episode reaches HORIZON (100) steps. ``state`` can be read and
    set (a length-6 array) so a transition can be taken from any state; ``true_mask`` is the
    car-v0's (7, 6) ground truth. ``render_mode="rgb_array"`` returns an (H, W, 3) uint8 image of the
    road plane, the trail, the car and the star (pure numpy, no display).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, render_size: int = 256) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if not isinstance(render_size, (int, np.integer)) or render_size < 32:
            raise ValueError(f"render_size must be an int >= 32 (pixels), got {render_size!r}")
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._state: np.ndarray | None = None
        self.elapsed_steps = 0
        self._trail: list[np.ndarray] = []
        self._arrived = False  # the arrival bonus was paid in this episode

    # -- state access ------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """A copy of the current state (d, v, v_x, v_y, p_x, p_y); requires a prior reset().

        Setting it (a finite length-6 array) places the car without touching the episode's step
        count, so the next step() is a transition from exactly that state.
        """
        if self._state is None:
            raise RuntimeError("CarDrivingEnv.state is unset: call reset() first")
        return self._state.copy()

    @state.setter
    def state(self, value: Any) -> None:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (STATE_DIM,):
            raise ValueError(
                f"state must be a length-{STATE_DIM} array (d, v, v_x, v_y, p_x, p_y), got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"state must be finite, got {arr.tolist()}")
        self._state = arr.copy()
        self._arrived = False  # a placed car starts a fresh transition, bonus included
        # The car is placed, not driven there: the trail restarts at the new position.
        self._trail = [self._state[4:6].copy()]

    @property
    def true_mask(self) -> np.ndarray:
        """car-v0's (7, 6) boolean ground-truth mask (rows: d, v, v_x, v_y, p_x, p_y, a)."""
        return TRUE_MASK.copy()

    # -- gymnasium API -----------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        heading = rng.uniform(-np.pi, np.pi)
        speed = V_MAX * rng.uniform(0.5, 1.0)
        self._state = np.array([heading, speed, speed * np.cos(heading), speed * np.sin(heading), 0.0, 0.0])
        self.elapsed_steps = 0
        self._arrived = False
        self._trail = [self._state[4:6].copy()]
        return self._state.copy(), {"distance": float(goal_distance(self._state))}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("CarDrivingEnv.step called before reset()")
        act = np.asarray(action, dtype=np.float64).reshape(-1)
        if act.shape != (ACTION_DIM,):
            raise ValueError(
                f"action must hold exactly {ACTION_DIM} value (the steering), got shape {np.shape(action)}"
            )
        steer = float(act[0])
        if not math.isfinite(steer):
            raise ValueError(f"action must be finite, got {steer}")
        noise = self.np_random.standard_normal(STATE_DIM)
        # Scalar form of transition() (same formulas, same noise order): ~5x faster per step than
        # the vectorised function, which matters for 100k-step dataset builds.
        steer = min(1.0, max(-1.0, steer))
        d, v, v_x, v_y, p_x, p_y = self._state.tolist()
        e1, e2, e3, e4, e5, e6 = noise.tolist()
        next_d = d + KAPPA * steer + SIGMA_D * e1
        next_v = min(V_MAX, max(0.0, v + ALPHA * (V_MAX * (1.0 - BETA * abs(steer)) - v) + SIGMA_V * e2))
        next_px = p_x + v_x + SIGMA_P * e5
        next_py = p_y + v_y + SIGMA_P * e6
        next_state = np.array(
            [
                next_d,
                next_v,
                v * math.cos(next_d) + SIGMA_VEL * e3,
                v * math.sin(next_d) + SIGMA_VEL * e4,
                next_px,
                next_py,
            ]
        )
        dist = math.hypot(p_x - _GOAL_X, p_y - _GOAL_Y)
        next_dist = math.hypot(next_px - _GOAL_X, next_py - _GOAL_Y)
        terminated = next_dist < GOAL_RADIUS
        # The arrival bonus is paid once per episode: a caller that steps on after termination
        # (gymnasium leaves that undefined) must not collect it again.
        bonus = 50.0 if terminated and not self._arrived else 0.0
        step_reward = 10.0 * (dist - next_dist) - 0.5 + bonus
        self._arrived = self._arrived or terminated
        self._state = next_state
        self.elapsed_steps += 1
        if self.render_mode is not None:  # the trail is only drawn, so only kept when rendering
            self._trail.append(next_state[4:6].copy())
        truncated = self.elapsed_steps >= HORIZON
        return next_state.copy(), float(step_reward), bool(terminated), bool(truncated), {"distance": next_dist}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("CarDrivingEnv.render() called without render_mode; pass render_mode='rgb_array'")
            return None
        if self._state is None:
            raise RuntimeError("CarDrivingEnv.render called before reset()")
        return _render_frame(self._state, np.array(self._trail), self.render_size)


class CarExpert:
    """Scripted expert: steer toward the goal with a proportional controller on the heading error.

    ``a = clip(gain * wrap(atan2(GOAL - p) - d), -1, 1)``; the default gain 1/KAPPA removes the
    heading error in one step when it is under KAPPA. Works on one observation (6,) -> (1,) or a
    batch (N, 6) -> (N, 1); actions are float32 like the action space.
    """

    def __init__(self, gain: float = 1.0 / KAPPA) -> None:
        if not np.isfinite(gain) or gain <= 0:
            raise ValueError(f"gain must be a positive finite number, got {gain!r}")
        self.gain = float(gain)

    def act(self, observations: Any) -> np.ndarray:
        """Steering for ``observations`` (..., 6)."""
        obs = _as_state_batch(observations, "observations")
        desired = np.arctan2(GOAL[1] - obs[..., 5], GOAL[0] - obs[..., 4])
        error = np.angle(np.exp(1j * (desired - obs[..., 0])))  # wrapped to (-pi, pi]
        return np.clip(self.gain * error, -1.0, 1.0)[..., None].astype(np.float32)

    __call__ = act


# -- rendering (numpy rasteriser) ----------------------------------------------------------------
_VIEW_LOW, _VIEW_HIGH = -3.0, 9.0  # world window (both axes): start (0, 0) and goal (6, 6) inside
_ROAD = np.array([86, 90, 96], dtype=np.uint8)
_GRID = np.array([112, 117, 124], dtype=np.uint8)
_TRAIL = np.array([250, 220, 60], dtype=np.uint8)
_CAR = np.array([220, 40, 40], dtype=np.uint8)
_CAR_NOSE = np.array([255, 255, 255], dtype=np.uint8)
_STAR = np.array([255, 200, 0], dtype=np.uint8)


def _world_to_pixel(points: np.ndarray, size: int) -> np.ndarray:
    """(N, 2) world (x, y) -> (N, 2) pixel (col, row), y up."""
    scale = size / (_VIEW_HIGH - _VIEW_LOW)
    col = (points[:, 0] - _VIEW_LOW) * scale
    row = (_VIEW_HIGH - points[:, 1]) * scale
    return np.stack([col, row], axis=1)


def _fill_polygon(image: np.ndarray, vertices_px: np.ndarray, color: np.ndarray) -> None:
    """Even-odd fill of a (possibly non-convex) polygon given in pixel coordinates."""
    size = image.shape[0]
    lo = np.clip(np.floor(vertices_px.min(axis=0)).astype(int), 0, size - 1)
    hi = np.clip(np.ceil(vertices_px.max(axis=0)).astype(int), 0, size - 1)
    if np.any(hi < lo):
        return
    cols, rows = np.meshgrid(np.arange(lo[0], hi[0] + 1) + 0.5, np.arange(lo[1], hi[1] + 1) + 0.5)
    inside = np.zeros(cols.shape, dtype=bool)
    x0, y0 = vertices_px[:, 0], vertices_px[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    for xa, ya, xb, yb in zip(x0, y0, x1, y1, strict=True):
        crosses = (ya > rows) != (yb > rows)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = xa + (rows - ya) * (xb - xa) / (yb - ya)
        inside ^= crosses & (cols < x_at)
    region = image[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    region[inside] = color


def _draw_polyline(image: np.ndarray, points_px: np.ndarray, color: np.ndarray) -> None:
    size = image.shape[0]
    if len(points_px) == 1:
        points_px = np.repeat(points_px, 2, axis=0)
    for start, end in zip(points_px[:-1], points_px[1:], strict=True):
        n = max(2, int(np.ceil(np.abs(end - start).max())) + 1)
        samples = start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)
        for dc in (0, 1):  # two pixels thick
            for dr in (0, 1):
                c = np.floor(samples[:, 0]).astype(int) + dc
                r = np.floor(samples[:, 1]).astype(int) + dr
                ok = (c >= 0) & (c < size) & (r >= 0) & (r < size)
                image[r[ok], c[ok]] = color


def _star_vertices(center: np.ndarray, outer: float, inner: float) -> np.ndarray:
    angles = np.pi / 2 + np.arange(10) * np.pi / 5
    radii = np.where(np.arange(10) % 2 == 0, outer, inner)
    return center + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)


def _render_frame(state: np.ndarray, trail: np.ndarray, size: int) -> np.ndarray:
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = _ROAD
    # Grid lines every world unit: the road plane.
    for coord in np.arange(np.ceil(_VIEW_LOW), np.floor(_VIEW_HIGH) + 1):
        px = int(_world_to_pixel(np.array([[coord, coord]]), size)[0, 0])
        row = int(_world_to_pixel(np.array([[coord, coord]]), size)[0, 1])
        if 0 <= px < size:
            image[:, px] = _GRID
        if 0 <= row < size:
            image[row, :] = _GRID
    _fill_polygon(image, _world_to_pixel(_star_vertices(GOAL, GOAL_RADIUS, 0.4 * GOAL_RADIUS), size), _STAR)
    _draw_polyline(image, _world_to_pixel(trail, size), _TRAIL)
    heading = state[0]
    forward = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    centre = state[4:6]
    half_len, half_wid = 0.35, 0.18
    body = np.array(
        [
            centre + half_len * forward + half_wid * left,
            centre - half_len * forward + half_wid * left,
            centre - half_len * forward - half_wid * left,
            centre + half_len * forward - half_wid * left,
        ]
    )
    _fill_polygon(image, _world_to_pixel(body, size), _CAR)
    nose = np.array(
        [
            centre + half_len * forward,
            centre + 0.4 * half_len * forward + half_wid * left,
            centre + 0.4 * half_len * forward - half_wid * left,
        ]
    )
    _fill_polygon(image, _world_to_pixel(nose, size), _CAR_NOSE)
    return image
