"""The trained policy as a standalone object: `Policy.predict(obs)`, `save(path)`, `Policy.load(path)`.

A `Policy` holds only the actor of a SAC agent (the squashed-Gaussian network and the action
bounds), which is all that acting needs; critics, optimisers and the replay state stay in the
training checkpoint.

File format (`save`): one torch file written with `torch.save`, holding a dict of tensors (the
actor's parameters) and plain data (dimensions, bounds as lists of floats, network widths, env id)
plus a JSON string of user metadata. Nothing in it needs a pickled class, so it is read back with
torch's weights-only unpickler, by `Policy.load` and by a plain `torch.load(path, weights_only=True)`:
a policy file handed over by someone else cannot run code when it is opened.

`Policy.load` also reads the full agent state that `SACAgent.state_dict()` gives, as written by
`focus_rs.utils.checkpoint.atomic_save` (the `policy.pt` of run directories written before the
pipeline saved a `Policy`): the actor and bounds are taken from it, the rest is ignored.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from focus_rs.policies.sac import SquashedGaussianActor
from focus_rs.utils.checkpoint import CheckpointError, atomic_save, load_checkpoint

if TYPE_CHECKING:
    from focus_rs.policies.sac import SACAgent

__all__ = ["POLICY_FORMAT", "POLICY_FORMAT_VERSION", "Policy", "PolicyFileError", "load_policy"]

# Tag and version of the file written by `Policy.save`; `load` refuses other versions by name.
POLICY_FORMAT = "focus-rs/policy"
POLICY_FORMAT_VERSION = 1
# The file a run directory keeps its final policy in.
RUN_POLICY_FILE = "policy.pt"
# Keys of `SACAgent.state_dict()` that acting needs.
_AGENT_STATE_KEYS = ("obs_dim", "act_dim", "action_low", "action_high", "config", "actor")


class PolicyFileError(CheckpointError):
    """A policy file is missing, unreadable, of another format, or inconsistent."""


def _bounds(values: Any, act_dim: int, name: str) -> np.ndarray:
    try:
        array = np.broadcast_to(np.asarray(values, dtype=np.float64), (act_dim,)).copy()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number or {act_dim} numbers, got {values!r}") from exc
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array}")
    return array


class Policy:
    """A squashed-Gaussian SAC actor with its action bounds, for acting outside training.

    obs_dim, act_dim: observation and action dimensions.
    action_low, action_high: Box bounds (a scalar or act_dim numbers); actions are kept inside them.
    hidden_sizes: widths of the actor's hidden layers.
    env_id: the environment the policy was trained for, when known.
    metadata: extra JSON-compatible information stored with the policy (algo, dataset, seed...).
    seed: seed of the policy's own generator, used only by `predict(..., deterministic=False)`.
    device: torch device of the network.

    A new `Policy` has freshly initialised weights; use `Policy.from_agent`, `Policy.load` or
    `load_policy` to get a trained one.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        action_low: Any,
        action_high: Any,
        hidden_sizes: tuple[int, ...] = (256, 256),
        *,
        env_id: str | None = None,
        metadata: Mapping[str, Any] | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        for name, value in (("obs_dim", obs_dim), ("act_dim", act_dim)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.action_low = _bounds(action_low, self.act_dim, "action_low")
        self.action_high = _bounds(action_high, self.act_dim, "action_high")
        if np.any(self.action_high <= self.action_low):
            raise ValueError(
                f"action_high must exceed action_low elementwise, got {self.action_low} and {self.action_high}"
            )
        sizes = tuple(hidden_sizes)
        if not sizes or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h <= 0 for h in sizes):
            raise ValueError(f"hidden_sizes must be positive integer widths, got {hidden_sizes!r}")
        self.hidden_sizes: tuple[int, ...] = tuple(int(h) for h in sizes)
        if env_id is not None and not isinstance(env_id, str):
            raise TypeError(f"env_id must be a str or None, got {type(env_id).__name__}")
        self.env_id = env_id
        self.metadata: dict[str, Any] = _plain_metadata(metadata)
        self.device = torch.device(device)
        # Initialisation must not draw from (or advance) the caller's global torch RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            self.actor = SquashedGaussianActor(
                self.obs_dim, self.act_dim, self.hidden_sizes, self.action_low, self.action_high
            ).to(self.device)
        self.actor.eval()
        self.actor.requires_grad_(False)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))

    # ---------------------------------------------------------------- acting
    def reseed(self, seed: int) -> None:
        """Restart the generator that `predict(..., deterministic=False)` samples from."""
        self.generator.manual_seed(int(seed))

    def predict(self, obs: Any, deterministic: bool = True) -> np.ndarray:
        """Action for one observation (obs_dim,) -> (act_dim,), or a batch (N, obs_dim) -> (N, act_dim).

        deterministic: True gives the mean action (what evaluation uses); False samples from the
        policy with its own seeded generator (see `reseed`). Actions are float64 numpy arrays within
        [action_low, action_high].
        """
        if not isinstance(deterministic, (bool, np.bool_)):
            raise TypeError(f"deterministic must be a bool, got {type(deterministic).__name__}")
        if isinstance(obs, torch.Tensor):
            obs = obs.detach().cpu().numpy()
        try:
            obs_array = np.asarray(obs, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"obs must be a numeric array, got {type(obs).__name__}: {exc}") from exc
        if obs_array.ndim not in (1, 2) or obs_array.shape[-1] != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.obs_dim},) or (N, {self.obs_dim}), got {obs_array.shape}")
        if not np.all(np.isfinite(obs_array)):
            raise ValueError("obs contains NaN or infinite values")
        single = obs_array.ndim == 1
        obs_tensor = torch.as_tensor(obs_array, device=self.device).reshape(-1, self.obs_dim)
        noise = None
        if not deterministic:
            noise = torch.randn((obs_tensor.shape[0], self.act_dim), generator=self.generator, device=self.device)
        with torch.no_grad():
            action, _ = self.actor(obs_tensor, noise)
        out = action.cpu().numpy().astype(np.float64)
        # tanh can round to exactly +-1 in float32; the clip keeps the scaled action inside the box.
        out = np.clip(out, self.action_low, self.action_high)
        return out[0] if single else out

    # ------------------------------------------------------------ conversion
    @classmethod
    def from_agent(
        cls,
        agent: SACAgent,
        *,
        env_id: str | None = None,
        metadata: Mapping[str, Any] | None = None,
        seed: int | None = None,
    ) -> Policy:
        """The acting part of a `SACAgent`: its actor's weights (copied) and its action bounds.

        seed: seed of the policy's sampling generator (None: the agent's seed).
        """
        policy = cls(
            agent.obs_dim,
            agent.act_dim,
            agent.action_low,
            agent.action_high,
            tuple(agent.config.hidden_sizes),
            env_id=env_id,
            metadata=metadata,
            seed=agent.seed if seed is None else int(seed),
            device=agent.device,
        )
        policy.actor.load_state_dict(agent.actor.state_dict())
        return policy

    def to_state(self) -> dict[str, Any]:
        """The saved form: tensors, plain numbers, lists and strings only."""
        return {
            "format": POLICY_FORMAT,
            "format_version": POLICY_FORMAT_VERSION,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_low": [float(v) for v in self.action_low],
            "action_high": [float(v) for v in self.action_high],
            "hidden_sizes": list(self.hidden_sizes),
            "env_id": self.env_id,
            "metadata_json": json.dumps(self.metadata, allow_nan=False, sort_keys=True),
            "actor": {key: value.detach().cpu().clone() for key, value in self.actor.state_dict().items()},
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the policy atomically (tensors and plain data; see the module doc). Returns the path."""
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
        return atomic_save(self.to_state(), path)

    @classmethod
    def from_state(
        cls, state: Mapping[str, Any], *, source: str = "policy", device: str | torch.device = "cpu"
    ) -> Policy:
        """Rebuild from `to_state()` output or from a `SACAgent.state_dict()`."""
        if not isinstance(state, Mapping):
            raise PolicyFileError(f"{source}: expected a dict, got {type(state).__name__}")
        if "format" in state:
            return cls._from_policy_state(state, source, device)
        if all(key in state for key in _AGENT_STATE_KEYS):
            return cls._from_agent_state(state, source, device)
        raise PolicyFileError(
            f"{source}: neither a focus-rs policy (no 'format' key) nor a SAC agent state "
            f"(needs keys {list(_AGENT_STATE_KEYS)}); it has keys {sorted(map(str, state))}"
        )

    @classmethod
    def _from_policy_state(cls, state: Mapping[str, Any], source: str, device: str | torch.device) -> Policy:
        if state.get("format") != POLICY_FORMAT:
            raise PolicyFileError(f"{source}: not a focus-rs policy (format {state.get('format')!r})")
        if state.get("format_version") != POLICY_FORMAT_VERSION:
            raise PolicyFileError(
                f"{source}: policy format_version {state.get('format_version')!r} is not supported "
                f"(this focus-rs reads {POLICY_FORMAT_VERSION})"
            )
        required = (
            "obs_dim",
            "act_dim",
            "action_low",
            "action_high",
            "hidden_sizes",
            "env_id",
            "metadata_json",
            "actor",
        )
        missing = [key for key in required if key not in state]
        if missing:
            raise PolicyFileError(f"{source}: policy lacks field(s) {missing}")
        try:
            metadata = json.loads(state["metadata_json"])
        except (TypeError, json.JSONDecodeError) as exc:
            raise PolicyFileError(f"{source}: metadata_json is not valid JSON: {exc}") from exc
        return cls._build(
            source,
            device,
            obs_dim=state["obs_dim"],
            act_dim=state["act_dim"],
            action_low=state["action_low"],
            action_high=state["action_high"],
            hidden_sizes=tuple(state["hidden_sizes"]),
            env_id=state["env_id"],
            metadata=metadata,
            actor=state["actor"],
        )

    @classmethod
    def _from_agent_state(cls, state: Mapping[str, Any], source: str, device: str | torch.device) -> Policy:
        config = state["config"]
        if not isinstance(config, Mapping) or "hidden_sizes" not in config:
            raise PolicyFileError(f"{source}: the agent state's config lacks hidden_sizes")
        return cls._build(
            source,
            device,
            obs_dim=state["obs_dim"],
            act_dim=state["act_dim"],
            action_low=state["action_low"],
            action_high=state["action_high"],
            hidden_sizes=tuple(config["hidden_sizes"]),
            env_id=None,
            metadata={"source": "sac_agent_state", "num_updates": state.get("num_updates")},
            actor=state["actor"],
            seed=state.get("seed", 0),
        )

    @classmethod
    def _build(cls, source: str, device: str | torch.device, *, actor: Any, seed: Any = 0, **fields: Any) -> Policy:
        try:
            policy = cls(**fields, seed=int(seed), device=device)
        except (TypeError, ValueError) as exc:
            raise PolicyFileError(f"{source}: invalid policy fields: {exc}") from exc
        if not isinstance(actor, Mapping) or not all(isinstance(v, torch.Tensor) for v in actor.values()):
            raise PolicyFileError(f"{source}: 'actor' must be a dict of tensors")
        try:
            policy.actor.load_state_dict(dict(actor))
        except RuntimeError as exc:  # missing/unexpected keys or mismatched shapes
            raise PolicyFileError(
                f"{source}: the actor weights do not fit obs_dim={policy.obs_dim}, act_dim={policy.act_dim}, "
                f"hidden_sizes={policy.hidden_sizes}: {exc}"
            ) from exc
        stored_scale = policy.actor.action_scale.detach().cpu().numpy()
        expected_scale = (policy.action_high - policy.action_low) / 2.0
        # The network scales tanh by buffers it carries; they must agree with the stated bounds.
        if not np.allclose(stored_scale, expected_scale, rtol=1e-6, atol=1e-6):
            raise PolicyFileError(f"{source}: the actor's action scale {stored_scale} contradicts the bounds")
        return policy

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, device: str | torch.device = "cpu") -> Policy:
        """Read a policy file (`save`'s format, or a SAC agent state) with the weights-only unpickler.

        Raises `PolicyFileError` (a `CheckpointError`) naming the file and the problem: missing,
        corrupted, holding pickled objects (refused, nothing in it runs), or of another format.
        """
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
        source = str(path)
        # torch.save writes a zip archive; anything else (a truncated download, a text file) is named
        # as such instead of being reported by the unpickler as a refused object.
        if Path(path).is_file() and not zipfile.is_zipfile(path):
            raise PolicyFileError(f"policy file {source!r} is corrupted or not a torch file (not a zip archive)")
        try:
            state = load_checkpoint(path)
        except PolicyFileError:
            raise
        except CheckpointError as exc:
            raise PolicyFileError(str(exc).replace("checkpoint", "policy file", 1)) from exc
        return cls.from_state(state, source=source, device=device)

    def __repr__(self) -> str:
        env = f", env_id={self.env_id!r}" if self.env_id else ""
        return f"Policy(obs_dim={self.obs_dim}, act_dim={self.act_dim}, hidden_sizes={self.hidden_sizes}{env})"


def _plain_metadata(metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    """`metadata` as a JSON round-trip (so what is saved is exactly what is loaded), or a clear error."""
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise TypeError(f"metadata must be a mapping, got {type(metadata).__name__}")

    def default(value: Any) -> Any:
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
        raise TypeError(f"metadata values must be JSON data, got {type(value).__name__}")

    try:
        text = json.dumps(dict(metadata), default=default, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"metadata is not JSON-compatible: {exc}") from exc
    result: dict[str, Any] = json.loads(text)
    return result


def load_policy(run_dir_or_file: str | os.PathLike[str], *, device: str | torch.device = "cpu") -> Policy:
    """The trained policy of a run directory (its `policy.pt`) or of a policy file.

    Reads both `Policy.save` files and SAC agent states (see the module doc), weights-only.
    """
    if not isinstance(run_dir_or_file, (str, os.PathLike)):
        raise TypeError(f"run_dir_or_file must be a path, got {type(run_dir_or_file).__name__}")
    path = Path(run_dir_or_file)
    if path.is_dir():
        candidate = path / RUN_POLICY_FILE
        if not candidate.is_file():
            present = sorted(p.name for p in path.iterdir())[:20]
            raise PolicyFileError(
                f"run directory {str(path)!r} has no {RUN_POLICY_FILE} (has the run finished?); it holds {present}"
            )
        path = candidate
    elif not path.exists():
        raise PolicyFileError(f"{str(path)!r} does not exist (expected a run directory or a policy file)")
    return Policy.load(path, device=device)
