"""`TransitionDataset`: offline transitions in the D4RL layout, validated on construction.

Layout: observations (N, n_s), actions (N, n_a), rewards (N,), next_observations (N, n_s) as
float32; terminals (N,) and timeouts (N,) as bool. Transitions are stored episode after episode; an
episode ends at a transition flagged `terminals` (the env terminated) or `timeouts` (it was truncated:
time limit, or the episode was cut by the dataset's size or by mixing). Inside an episode
next_observations[t] == observations[t + 1]; at an episode end next_observations[t] is the real last
observation of that episode, never the first observation of the next one.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FLOAT_KEYS: tuple[str, ...] = ("observations", "actions", "rewards", "next_observations")
BOOL_KEYS: tuple[str, ...] = ("terminals", "timeouts")
ARRAY_KEYS: tuple[str, ...] = FLOAT_KEYS + BOOL_KEYS
METADATA_KEYS: tuple[str, ...] = (
    "env_id",
    "kind",
    "seed",
    "size",
    "random_return",
    "expert_return",
    "spec_version",
    "package_version",
)


class DatasetValidationError(ValueError):
    """A dataset array has the wrong shape, dtype or values; the message names the array and index."""


def _first_index(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))[0])


@dataclass
class TransitionDataset:
    """Offline transitions plus metadata (see the module docstring for the layout).

    The constructor is strict (float32 and bool dtypes, matching lengths, finite values, consistent
    episodes) and raises `DatasetValidationError` naming the first offending array and index;
    `from_arrays` converts other numeric dtypes first.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.metadata, Mapping):
            raise TypeError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        self.metadata = dict(self.metadata)
        self.validate()

    # ---------------------------------------------------------------- checks
    def validate(self) -> None:
        """Check shapes, dtypes, finiteness and episode consistency (first offending index)."""
        for key in ARRAY_KEYS:
            if not isinstance(getattr(self, key), np.ndarray):
                raise DatasetValidationError(f"{key} must be a numpy array, got {type(getattr(self, key)).__name__}")
        for key in FLOAT_KEYS:
            if getattr(self, key).dtype != np.float32:
                raise DatasetValidationError(f"{key} must have dtype float32, got {getattr(self, key).dtype}")
        for key in BOOL_KEYS:
            if getattr(self, key).dtype != np.bool_:
                raise DatasetValidationError(f"{key} must have dtype bool, got {getattr(self, key).dtype}")
        obs, nxt = self.observations, self.next_observations
        if obs.ndim != 2:
            raise DatasetValidationError(f"observations must be 2-D (N, obs_dim), got shape {obs.shape}")
        n, obs_dim = obs.shape
        if self.actions.ndim != 2 or self.actions.shape[0] != n:
            raise DatasetValidationError(f"actions must have shape ({n}, act_dim), got {self.actions.shape}")
        expected = {"rewards": (n,), "next_observations": (n, obs_dim), "terminals": (n,), "timeouts": (n,)}
        for key, shape in expected.items():
            if getattr(self, key).shape != shape:
                raise DatasetValidationError(f"{key} must have shape {shape}, got {getattr(self, key).shape}")
        for key in FLOAT_KEYS:
            bad = ~np.isfinite(getattr(self, key))
            if bad.any():
                raise DatasetValidationError(f"{key} has a non-finite value at index {_first_index(bad)}")
        if n > 1:
            continues = ~(self.terminals[:-1] | self.timeouts[:-1])
            broken = continues & np.any(nxt[:-1] != obs[1:], axis=1)
            if broken.any():
                i = int(np.flatnonzero(broken)[0])
                raise DatasetValidationError(
                    f"next_observations[{i}] differs from observations[{i + 1}] although transition {i} "
                    "is neither terminal nor a timeout (episode boundary not flagged?)"
                )

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], metadata: Mapping[str, Any] | None = None) -> TransitionDataset:
        """Build from arrays of any numeric dtype (floats cast to float32; 0/1 flags to bool).

        Raises `DatasetValidationError` naming a missing key, a non-numeric array or a flag array
        with values other than 0/1.
        """
        missing = [k for k in ARRAY_KEYS if k not in arrays]
        if missing:
            raise DatasetValidationError(f"dataset lacks arrays {missing}; expected {list(ARRAY_KEYS)}")
        converted: dict[str, np.ndarray] = {}
        for key in FLOAT_KEYS:
            arr = np.asarray(arrays[key])
            if arr.dtype.kind not in "fiub":
                raise DatasetValidationError(f"{key} must be numeric, got dtype {arr.dtype}")
            converted[key] = np.ascontiguousarray(arr, dtype=np.float32)
        if converted["actions"].ndim == 1:  # a scalar action column, as some D4RL files store it
            converted["actions"] = converted["actions"][:, None]
        for key in BOOL_KEYS:
            arr = np.asarray(arrays[key])
            if arr.dtype.kind not in "fiub":
                raise DatasetValidationError(f"{key} must be boolean or 0/1, got dtype {arr.dtype}")
            if arr.dtype != np.bool_:
                bad = (arr != 0) & (arr != 1)
                if bad.any():
                    raise DatasetValidationError(
                        f"{key} must hold only 0/1, got {arr[_first_index(bad)].item()!r} at index {_first_index(bad)}"
                    )
            converted[key] = np.ascontiguousarray(arr, dtype=np.bool_)
        return cls(**converted, metadata=dict(metadata or {}))

    # ------------------------------------------------------------ properties
    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        """Observation dimension n_s."""
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        """Action dimension n_a."""
        return int(self.actions.shape[1])

    def arrays(self) -> dict[str, np.ndarray]:
        """The six arrays by name (no copies)."""
        return {key: getattr(self, key) for key in ARRAY_KEYS}

    def episode_ends(self) -> np.ndarray:
        """Indices of the last transition of each episode (the last transition always ends one)."""
        ends = np.flatnonzero(self.terminals | self.timeouts)
        if len(self) and (ends.size == 0 or ends[-1] != len(self) - 1):
            ends = np.append(ends, len(self) - 1)
        return ends

    def episode_slices(self) -> list[slice]:
        """One slice per episode, in storage order."""
        ends = self.episode_ends()
        starts = np.concatenate([[0], ends[:-1] + 1]) if ends.size else np.zeros(0, dtype=int)
        return [slice(int(s), int(e) + 1) for s, e in zip(starts, ends, strict=True)]

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of every episode (cut episodes included), float64."""
        return np.array([float(self.rewards[s].sum(dtype=np.float64)) for s in self.episode_slices()])

    def normalized_score(self, returns: Any) -> np.ndarray:
        """100 * (R - random_return) / (expert_return - random_return), with this dataset's references."""
        low, high = self.metadata.get("random_return"), self.metadata.get("expert_return")
        if low is None or high is None:
            raise ValueError("metadata lacks random_return/expert_return; no normalised score for this dataset")
        return 100.0 * (np.asarray(returns, dtype=np.float64) - float(low)) / (float(high) - float(low))

    def select(self, index: np.ndarray, metadata: Mapping[str, Any] | None = None) -> TransitionDataset:
        """A new dataset of the rows `index` (their episode flags must still describe valid episodes)."""
        idx = np.asarray(index)
        return TransitionDataset(
            **{k: v[idx].copy() for k, v in self.arrays().items()},
            metadata=dict(self.metadata if metadata is None else metadata),
        )

    def to_torch_batch(self, device: str = "cpu") -> dict[str, Any]:
        """All transitions as a SAC batch dict of float32 tensors (terminals as 0/1 floats)."""
        import torch

        return {
            "observations": torch.as_tensor(self.observations, device=device),
            "actions": torch.as_tensor(self.actions, device=device),
            "rewards": torch.as_tensor(self.rewards, device=device),
            "next_observations": torch.as_tensor(self.next_observations, device=device),
            "terminals": torch.as_tensor(self.terminals.astype(np.float32), device=device),
        }

    def save(self, path_or_id: str | os.PathLike[str], overwrite: bool = False) -> Path:
        """Write to a `.npz` / `.hdf5` / `.h5` file or a local Minari id (see `focus_rs.data.save_dataset`).

        An existing target is refused unless `overwrite`; the write is atomic. Returns the path written.
        """
        from focus_rs.data.storage import save_dataset

        return save_dataset(self, path_or_id, overwrite=overwrite)

    def content_equal(self, other: TransitionDataset) -> bool:
        """Same arrays (bytes and dtypes) and same metadata."""
        return all(
            a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
            for a, b in ((getattr(self, k), getattr(other, k)) for k in ARRAY_KEYS)
        ) and json.dumps(self.metadata, sort_keys=True) == json.dumps(other.metadata, sort_keys=True)

    def summary(self) -> dict[str, Any]:
        """Size, episodes and return statistics (for `focus-rs dataset info`)."""
        returns = self.episode_returns()
        out: dict[str, Any] = {
            "transitions": len(self),
            "episodes": int(returns.size),
            "terminals": int(self.terminals.sum()),
            "timeouts": int(self.timeouts.sum()),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "episode_return_mean": float(returns.mean()) if returns.size else float("nan"),
            "episode_return_std": float(returns.std()) if returns.size else float("nan"),
            "reward_mean": float(self.rewards.mean()) if len(self) else float("nan"),
        }
        if (
            returns.size
            and self.metadata.get("random_return") is not None
            and self.metadata.get("expert_return") is not None
        ):
            out["normalized_score_mean"] = float(self.normalized_score(returns).mean())
        return out


def dataset_fingerprint(ds: TransitionDataset) -> str:
    """sha256 (hex) of the six arrays: name, dtype, shape and bytes of each, in `ARRAY_KEYS` order.

    Metadata is left out (it holds the package version), so the fingerprint says whether two
    datasets hold the same transitions, e.g. whether a resumed run sees the data it started with.
    """
    if not isinstance(ds, TransitionDataset):
        raise TypeError(f"dataset_fingerprint needs a TransitionDataset, got {type(ds).__name__}")
    digest = hashlib.sha256()
    for key in ARRAY_KEYS:
        arr = np.ascontiguousarray(getattr(ds, key))
        digest.update(f"{key}:{arr.dtype.str}:{arr.shape};".encode())
        # numpy declares ndarray.__buffer__ only for Python >= 3.12 in its stubs; ndarrays are buffers on 3.10+.
        digest.update(memoryview(arr).cast("B"))  # type: ignore[arg-type]
    return digest.hexdigest()


def concatenate(parts: list[TransitionDataset], metadata: Mapping[str, Any]) -> TransitionDataset:
    """Datasets one after another; each part's last transition must already end an episode."""
    if not parts:
        raise ValueError("concatenate needs at least one dataset")
    for i, part in enumerate(parts[:-1]):
        if len(part) and not (part.terminals[-1] or part.timeouts[-1]):
            raise ValueError(f"part {i} does not end with an episode end (its last transition is not flagged)")
    arrays = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ARRAY_KEYS}
    return TransitionDataset(**arrays, metadata=dict(metadata))
