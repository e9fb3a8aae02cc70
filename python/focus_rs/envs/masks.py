"""Reference causal masks: the car's spec table, and the InvertedPendulum-v5 Jacobian masks.

InvertedPendulum-v5 integrates with RK4 (timestep 0.02, frame_skip 2, so dt = 0.04): one env step
mixes every state variable into almost every next-state variable, so its exact one-step graph is
nearly dense. :func:`pendulum_jacobian_masks` measures that on the real MuJoCo simulator:

1. States: seeded rollouts of InvertedPendulum-v5, half with uniform random actions (like the
   random dataset) and half with a noisy PD balancing controller (like medium data; episodes cut
   at ``PD_EPISODE_CAP`` steps so many resets are covered). ``n_states`` (state, action) pairs are
   drawn without replacement, half from each pool.
2. Jacobian: central finite differences of the one-step map (qpos, qvel, ctrl) -> next
   observation (two ``mj_step`` calls, exactly what ``env.step`` does), step ``eps`` on each
   input, giving J of shape (n_states, 5, 4): rows (x, theta, x_dot, theta_dot, a), columns
   (x', theta', x_dot', theta_dot').
3. ``exact[i, j]`` = max over states of |J_ij| > ``EXACT_ABS_TOL`` (above finite-difference
   round-off: every nonzero sensitivity).
4. Standardised sensitivity S_ij = mean over states of |J_ij| * std(input i) / std(output j)
   (the effect of a one-standard-deviation change of input i, in standard deviations of output j,
   which is what a test on standardised data sees). ``effective[i, j]`` =
   S_ij >= ``rel_threshold`` * max_k S_kj (at least that fraction of the strongest parent of
   output j).

The computed masks ship as ``pendulum_masks.json`` next to this file, with the parameters.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import numpy as np

from focus_rs.envs.termination import CAR_STATE_DIM, PENDULUM_STATE_DIM

PENDULUM_ENV_ID = "InvertedPendulum-v5"
PENDULUM_INPUT_NAMES = ("x", "theta", "x_dot", "theta_dot", "a")
PENDULUM_OUTPUT_NAMES = ("x'", "theta'", "x_dot'", "theta_dot'")
PENDULUM_MASKS_FILE = "pendulum_masks.json"
#: Finite-difference round-off floor: |J| at or below this counts as zero (see module doc).
EXACT_ABS_TOL = 1e-7
#: Gains of the PD balancing controller a = clip(K . obs + noise, -3, 3) used to sample states.
PD_GAINS = np.array([1.0, 10.0, 1.0, 1.0])
PD_ACTION_NOISE = 0.5
PD_EPISODE_CAP = 200
#: Parameters of the shipped masks (pendulum_masks.json).
DEFAULT_N_STATES = 2000
DEFAULT_EPS = 1e-6
DEFAULT_REL_THRESHOLD = 0.05
DEFAULT_SEED = 0


def car_true_mask() -> np.ndarray:
    """The car's (7, 6) ground truth (the parents `CarDrivingEnv.step` uses), a fresh writable copy."""
    from focus_rs.envs.car_driving import TRUE_MASK

    assert TRUE_MASK.shape == (CAR_STATE_DIM + 1, CAR_STATE_DIM)
    return TRUE_MASK.copy()


def _sample_pendulum_inputs(n_states: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_states, 4) observations and (n_states,) actions from seeded rollouts (module doc, step 1)."""
    import gymnasium

    rng = np.random.default_rng(seed)
    env = gymnasium.make(PENDULUM_ENV_ID)
    try:
        pools: list[tuple[list[np.ndarray], list[float]]] = []
        quotas = (n_states // 2, n_states - n_states // 2)
        for pool_index, quota in enumerate(quotas):
            observations: list[np.ndarray] = []
            actions: list[float] = []
            episode = 0
            # Collect 3x the quota so the draw below does not take whole consecutive episodes.
            while len(observations) < 3 * quota:
                obs, _ = env.reset(seed=int(rng.integers(2**31)))
                for _step in range(PD_EPISODE_CAP if pool_index == 1 else 1000):
                    if pool_index == 0:
                        action = float(rng.uniform(-3.0, 3.0))
                    else:
                        action = float(np.clip(PD_GAINS @ obs + PD_ACTION_NOISE * rng.standard_normal(), -3.0, 3.0))
                    observations.append(obs.copy())
                    actions.append(action)
                    obs, _, terminated, truncated, _ = env.step(np.array([action], dtype=np.float32))
                    if terminated or truncated:
                        break
                episode += 1
            pools.append((observations, actions))
        chosen_obs, chosen_act = [], []
        for (observations, actions), quota in zip(pools, quotas, strict=True):
            pick = rng.choice(len(observations), size=quota, replace=False)
            chosen_obs.append(np.asarray(observations)[pick])
            chosen_act.append(np.asarray(actions)[pick])
        return np.concatenate(chosen_obs), np.concatenate(chosen_act)
    finally:
        env.close()


def pendulum_one_step(model: Any, data: Any, observation: np.ndarray, action: float, frame_skip: int = 2) -> np.ndarray:
    """The env's one-step map: set (qpos, qvel, ctrl), ``frame_skip`` mj_steps, read the obs."""
    import mujoco

    data.qpos[:] = observation[:2]
    data.qvel[:] = observation[2:]
    data.ctrl[:] = action
    data.time = 0.0
    for _ in range(frame_skip):
        mujoco.mj_step(model, data)
    return np.concatenate([data.qpos, data.qvel])


def pendulum_jacobians(observations: np.ndarray, actions: np.ndarray, eps: float, return_outputs: bool = False) -> Any:
    """Central-difference Jacobians (n, 5, 4) of the one-step map at each (observation, action).

    With ``return_outputs`` also returns the (n, 4) next observations at the unperturbed inputs.
    """
    import gymnasium
    import mujoco

    env = gymnasium.make(PENDULUM_ENV_ID)
    try:
        # A MujocoEnv; gymnasium types `unwrapped` as a plain Env, without `model` and `frame_skip`.
        base: Any = env.unwrapped
        model, frame_skip = base.model, base.frame_skip
        data = mujoco.MjData(model)
        n = len(observations)
        jac = np.empty((n, PENDULUM_STATE_DIM + 1, PENDULUM_STATE_DIM))
        outputs = np.empty((n, PENDULUM_STATE_DIM))
        for k in range(n):
            x = np.concatenate([observations[k], [actions[k]]])
            outputs[k] = pendulum_one_step(model, data, x[:4], x[4], frame_skip)
            for i in range(PENDULUM_STATE_DIM + 1):
                plus, minus = x.copy(), x.copy()
                plus[i] += eps
                minus[i] -= eps
                f_plus = pendulum_one_step(model, data, plus[:4], plus[4], frame_skip)
                f_minus = pendulum_one_step(model, data, minus[:4], minus[4], frame_skip)
                jac[k, i] = (f_plus - f_minus) / (2.0 * eps)
        return (jac, outputs) if return_outputs else jac
    finally:
        env.close()


def pendulum_jacobian_masks(
    n_states: int = DEFAULT_N_STATES,
    eps: float = DEFAULT_EPS,
    rel_threshold: float = DEFAULT_REL_THRESHOLD,
    seed: int = DEFAULT_SEED,
) -> dict[str, Any]:
    """Run the module-doc procedure on ``n_states`` sampled (state, action) pairs.

    Returns :func:`masks_from_samples`'s dict, with ``n_states`` and ``seed`` and the sampling
    controller added to ``parameters``.
    """
    if not isinstance(n_states, (int, np.integer)) or n_states < 2:
        raise ValueError(f"n_states must be an int >= 2, got {n_states!r}")
    _check_fd_parameters(eps, rel_threshold)
    observations, actions = _sample_pendulum_inputs(int(n_states), int(seed))
    result = masks_from_samples(observations, actions, eps, rel_threshold)
    result["parameters"] = {
        "n_states": int(n_states),
        "seed": int(seed),
        **result["parameters"],
        "pd_gains": PD_GAINS.tolist(),
        "pd_action_noise": PD_ACTION_NOISE,
        "pd_episode_cap": PD_EPISODE_CAP,
    }
    return result


def _check_fd_parameters(eps: float, rel_threshold: float) -> None:
    if not (np.isfinite(eps) and 0.0 < eps < 1e-2):
        raise ValueError(f"eps must be in (0, 1e-2), got {eps!r}")
    if not (np.isfinite(rel_threshold) and 0.0 <= rel_threshold <= 1.0):
        raise ValueError(f"rel_threshold must be in [0, 1], got {rel_threshold!r}")


def masks_from_samples(
    observations: Any,
    actions: Any,
    eps: float = DEFAULT_EPS,
    rel_threshold: float = DEFAULT_REL_THRESHOLD,
) -> dict[str, Any]:
    """Steps 2-4 of the module-doc procedure on given (state, action) pairs, e.g. a dataset's.

    ``observations``: (n, 4) InvertedPendulum-v5 observations; ``actions``: (n,) or (n, 1) forces
    in [-3, 3]. Keys of the result: ``exact``, ``effective`` (bool (5, 4)), ``max_abs_jacobian``,
    ``standardized_sensitivity``, ``relative_sensitivity`` (S / column max), all (5, 4) float
    arrays, and ``parameters``.
    """
    _check_fd_parameters(eps, rel_threshold)
    obs = np.asarray(observations, dtype=np.float64)
    act = np.asarray(actions, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[1] != PENDULUM_STATE_DIM or obs.shape[0] < 2:
        raise ValueError(f"observations must have shape (n >= 2, {PENDULUM_STATE_DIM}), got {obs.shape}")
    if act.shape == (obs.shape[0], 1):
        act = act[:, 0]
    if act.shape != (obs.shape[0],):
        raise ValueError(
            f"actions must have shape ({obs.shape[0]},) or ({obs.shape[0]}, 1) to match observations, got {act.shape}"
        )
    if not (np.isfinite(obs).all() and np.isfinite(act).all()):
        raise ValueError("observations and actions must be finite")
    if np.any(np.abs(act) > 3.0):
        raise ValueError(f"actions must lie in the control range [-3, 3], got max |a| = {np.abs(act).max()}")
    # Stay off the ctrl clamp at +-3 so the action derivative is two-sided.
    act = np.clip(act, -3.0 + 2 * eps, 3.0 - 2 * eps)
    jac, outputs = pendulum_jacobians(obs, act, float(eps), return_outputs=True)
    inputs = np.column_stack([obs, act])
    max_abs = np.abs(jac).max(axis=0)
    standardized = np.abs(jac).mean(axis=0) * inputs.std(axis=0)[:, None] / outputs.std(axis=0)[None, :]
    relative = standardized / standardized.max(axis=0, keepdims=True)
    return {
        "exact": max_abs > EXACT_ABS_TOL,
        "effective": relative >= rel_threshold,
        "max_abs_jacobian": max_abs,
        "standardized_sensitivity": standardized,
        "relative_sensitivity": relative,
        "parameters": {"eps": float(eps), "rel_threshold": float(rel_threshold), "exact_abs_tol": EXACT_ABS_TOL},
    }


def masks_to_json(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON document shipped as pendulum_masks.json from a :func:`pendulum_jacobian_masks` result."""
    import gymnasium
    import mujoco

    return {
        "env_id": PENDULUM_ENV_ID,
        "rows": list(PENDULUM_INPUT_NAMES),
        "columns": list(PENDULUM_OUTPUT_NAMES),
        "procedure": "focus_rs.envs.masks.pendulum_jacobian_masks (see the module docstring)",
        "parameters": result["parameters"],
        "versions": {"gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__},
        "exact": result["exact"].astype(int).tolist(),
        "effective": result["effective"].astype(int).tolist(),
        "max_abs_jacobian": np.round(result["max_abs_jacobian"], 10).tolist(),
        "standardized_sensitivity": np.round(result["standardized_sensitivity"], 10).tolist(),
        "relative_sensitivity": np.round(result["relative_sensitivity"], 10).tolist(),
    }


def load_pendulum_masks() -> dict[str, Any]:
    """The shipped masks: ``exact``/``effective`` bool (5, 4) arrays plus the JSON's other fields."""
    text = resources.files("focus_rs.envs").joinpath(PENDULUM_MASKS_FILE).read_text(encoding="utf-8")
    doc = json.loads(text)
    out: dict[str, Any] = dict(doc)
    for kind in ("exact", "effective"):
        mask = np.asarray(doc[kind], dtype=bool)
        if mask.shape != (PENDULUM_STATE_DIM + 1, PENDULUM_STATE_DIM):
            raise ValueError(f"{PENDULUM_MASKS_FILE}: '{kind}' must be a 5x4 0/1 table, got shape {mask.shape}")
        out[kind] = mask
    return out


def write_pendulum_masks(path: str, **kwargs: Any) -> dict[str, Any]:
    """Recompute (kwargs go to :func:`pendulum_jacobian_masks`) and write the JSON to ``path``."""
    doc = masks_to_json(pendulum_jacobian_masks(**kwargs))
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(_format_json(doc))
    return doc


def _format_json(doc: dict[str, Any]) -> str:
    """JSON with one matrix row per line (readable tables, stable diffs)."""
    lines = ["{"]
    items = list(doc.items())
    for index, (key, value) in enumerate(items):
        comma = "," if index < len(items) - 1 else ""
        if isinstance(value, list) and value and isinstance(value[0], list):
            rows = ",\n".join("  " + json.dumps(row) for row in value)
            lines.append(f" {json.dumps(key)}: [\n{rows}\n ]{comma}")
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}{comma}")
    lines.append("}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m focus_rs.envs.masks OUT.json: regenerate the shipped file
    import sys

    target = sys.argv[1] if len(sys.argv) > 1 else str(resources.files("focus_rs.envs").joinpath(PENDULUM_MASKS_FILE))
    print(_format_json(write_pendulum_masks(target)), end="")


class MaskFileError(ValueError):
    """A mask file is unreadable or does not hold a boolean (n_s + n_a, n_s) matrix; names the file."""


def parse_mask(spec: Any, shape: tuple[int, int], source: str = "mask") -> np.ndarray:
    """A mask given as nested lists / an array of booleans or 0/1 numbers, checked to be `shape`.

    Strings, other numbers (0.5, 2), ragged rows and a wrong shape are refused (MaskFileError naming
    `source`): silently reading them as True would train a world model on a mask nobody gave.
    """
    try:
        mask = np.asarray(spec)
    except (TypeError, ValueError) as exc:
        raise MaskFileError(f"{source}: the mask is not a rectangular matrix ({exc})") from None
    if mask.dtype == object or mask.dtype.kind not in "biuf":
        raise MaskFileError(f"{source}: the mask must hold booleans or 0/1, got dtype {mask.dtype}")
    if mask.shape != tuple(shape):
        raise MaskFileError(
            f"{source}: the mask must have shape {tuple(shape)} (n_s + n_a inputs, n_s outputs), got {mask.shape}"
        )
    if mask.dtype.kind != "b":
        bad = ~np.isin(mask, (0, 1))
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise MaskFileError(f"{source}: the mask must hold only 0/1 or booleans, got {mask[i, j]!r} at [{i}][{j}]")
    return mask.astype(bool)


def load_mask_file(path: Any, shape: tuple[int, int]) -> np.ndarray:
    """Read a mask JSON file (a run's mask.json, an object with a "mask" key, or a bare list of lists).

    Raises FileNotFoundError for a missing file and MaskFileError (a ValueError), one line naming the
    file, for anything else: not UTF-8, not JSON, no "mask" key, not a boolean matrix of `shape`.
    """
    from pathlib import Path

    source = str(path)
    if not Path(source).is_file():
        raise FileNotFoundError(f"mask file {source} not found")
    try:
        with open(source, encoding="utf-8") as handle:
            content = json.load(handle)
    except UnicodeDecodeError as exc:
        raise MaskFileError(f"{source}: not UTF-8 text, so not a mask file ({exc})") from None
    except json.JSONDecodeError as exc:
        raise MaskFileError(f"{source}: not valid JSON ({exc})") from None
    if isinstance(content, dict):
        if "mask" not in content:
            raise MaskFileError(f'{source}: a mask file object needs a "mask" key, got keys {sorted(content)[:10]}')
        content = content["mask"]
    if not isinstance(content, list):
        raise MaskFileError(
            f'{source}: expected a list of lists (or an object with "mask"), got {type(content).__name__}'
        )
    return parse_mask(content, shape, source)
