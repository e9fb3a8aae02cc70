"""Probabilistic ensemble dynamics models (MOPO / OfflineRL-Kit style), plain and causal.

Targets are the state delta s' - s and the reward; inputs (s, a) are standardised on the training
split. Two architectures share one class:

* ``shared`` (the plain base model, ``mask=None``): E members, each one MLP that predicts all
  n_s + 1 outputs (mean and log-variance of every output).
* ``per_output`` (the causal model, ``mask`` given): the paper's "Causal Structure Network" --
  one copy of the base model per output -- batched. There are E * (n_s + 1) small MLPs (n_s
  state outputs plus the reward); network (e, j) sees the inputs multiplied by the column
  mask[:, j] (plus input s_j itself, since the target is the delta s'_j - s_j), and the reward
  network sees the inputs multiplied by ``reward_mask`` (all ones unless given). Multiplying the
  standardised input by 0 removes every path from that input, so output j has an exactly zero
  gradient with respect to each masked input -- the same function class as separate copies.

All E (or E * G) networks run as one batched computation (`BatchedMLP`): no loop over members.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import nn

from focus_rs.utils.io import atomic_write_with
from focus_rs.utils.logs import progress_bar
from focus_rs.world_models.layers import BatchedLinear, BatchedMLP

FORMAT_VERSION = 1
HOLDOUT_SPLITS = ("random", "stratified")
# Settings left out of a fit's identity while they hold these values, so that a checkpoint written
# before the setting existed still resumes; a refusal message puts them back to name them.
_IDENTITY_DEFAULTS_OMITTED = {"holdout_split": "random"}
# Tukey's "far out" fences: a reward beyond Q1 - 3 IQR or Q3 + 3 IQR is a rare transition
# (the car's arrival bonus of +50 against per-step rewards of -6..+4; a pendulum's fall, reward 0).
FAR_OUT_FENCE = 3.0
_WEIGHTS_FILE = "weights.pt"
_META_FILE = "model.json"


@dataclass
class WorldModelConfig:
    """Settings of a probabilistic ensemble world model (defaults: MOPO / OfflineRL-Kit).

    Attributes:
        ensemble_size: number of members E trained together.
        num_elites: members kept for prediction, the best on the holdout split.
        hidden_dims: hidden widths of the shared (plain) model, one per hidden layer.
        per_output_hidden_dim: hidden width of each per-output network of the causal model
            (same number of layers as ``hidden_dims``); the paper copies the full base model
            (200), smaller widths are much cheaper on CPU.
        per_output_capacity: "fixed" (each per-output network is ``per_output_hidden_dim``
            wide) or "match_shared" (the widest per-output width whose n_s + 1 networks together
            have at most the parameters of one shared member with ``hidden_dims``; see
            `matched_per_output_width`; ``per_output_hidden_dim`` is then ignored). Default "fixed".
        weight_decays: L2 coefficient per layer (len(hidden_dims) + 1 values).
        learning_rate: Adam step size.
        batch_size: minibatch size per member.
        holdout_ratio: fraction of transitions held out for early stopping and elite choice.
        max_holdout: cap on the holdout size.
        holdout_split: how the holdout rows are drawn. "random" (MOPO): the first rows of a seeded
            permutation. "stratified": the same permutation taken stratum by stratum, so that each
            stratum supplies its share of the holdout (largest remainders, so the holdout keeps its
            size): rare transitions -- terminal ones (``terminals`` given to `fit`) and rewards
            outside Tukey's far-out fences -- then lie on both sides of the split in proportion,
            instead of the validation error, the early stop and the elites hanging on where a
            handful of them fall (see `holdout_strata`). Default "random".
        max_epochs_since_update: stop after this many epochs without a relative holdout
            improvement of ``improvement_threshold`` for any member.
        improvement_threshold: relative holdout improvement that counts (0.01 = 1%).
        max_epochs: hard cap on training epochs (None = only early stopping).
        max_gradient_steps: hard cap on optimiser steps, checked at the end of each epoch (None =
            no cap). Unlike ``max_epochs`` it bounds the work the same way for any dataset size: an
            epoch of 5000 transitions is 16 steps, of 100k 387.
        max_train_seconds: wall-clock cap on training (None = no cap).
        logvar_bound_coef: weight of the penalty coef * (sum max_logvar - sum min_logvar).
        init_max_logvar: initial upper log-variance bound.
        init_min_logvar: initial lower log-variance bound.
    """

    ensemble_size: int = 7
    num_elites: int = 5
    hidden_dims: tuple[int, ...] = (200, 200, 200, 200)
    per_output_hidden_dim: int = 200
    per_output_capacity: Literal["fixed", "match_shared"] = "fixed"
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    learning_rate: float = 1e-3
    batch_size: int = 256
    holdout_ratio: float = 0.2
    max_holdout: int = 1000
    holdout_split: Literal["random", "stratified"] = "random"
    max_epochs_since_update: int = 5
    improvement_threshold: float = 0.01
    max_epochs: int | None = None
    max_gradient_steps: int | None = None
    max_train_seconds: float | None = None
    logvar_bound_coef: float = 0.01
    init_max_logvar: float = 0.5
    init_min_logvar: float = -10.0

    def __post_init__(self) -> None:
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        self.weight_decays = tuple(float(w) for w in self.weight_decays)
        if self.ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {self.ensemble_size}")
        if not 1 <= self.num_elites <= self.ensemble_size:
            raise ValueError(f"num_elites must be in 1..ensemble_size={self.ensemble_size}, got {self.num_elites}")
        if len(self.weight_decays) != len(self.hidden_dims) + 1:
            raise ValueError(
                f"weight_decays needs len(hidden_dims) + 1 = {len(self.hidden_dims) + 1} values, "
                f"got {len(self.weight_decays)}"
            )
        if not 0.0 < self.holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1), got {self.holdout_ratio}")
        if self.batch_size < 1 or self.per_output_hidden_dim < 1 or min(self.hidden_dims, default=1) < 1:
            raise ValueError("batch_size, per_output_hidden_dim and hidden_dims must be positive")
        if self.holdout_split not in HOLDOUT_SPLITS:
            raise ValueError(f"holdout_split must be one of {HOLDOUT_SPLITS}, got {self.holdout_split!r}")
        if self.per_output_capacity not in ("fixed", "match_shared"):
            raise ValueError(f"per_output_capacity must be 'fixed' or 'match_shared', got {self.per_output_capacity!r}")
        for name in ("max_epochs", "max_gradient_steps"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {value!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> WorldModelConfig:
        """Build from a plain dict (JSON/TOML), rejecting unknown keys by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown world_model option(s) {unknown}; expected some of {sorted(known)}")
        return cls(**values)


@dataclass
class Prediction:
    """One model step for a batch of B (state, action) pairs (numpy in -> numpy out).

    Attributes:
        next_obs: sampled next state (B, n_s), each row from one random elite member.
        reward: sampled reward (B,).
        next_obs_mean: next state from the mean over elites of the predicted means (B, n_s).
        reward_mean: reward mean over elites (B,).
        member_std: predicted std of every elite member (n_elites, B, n_s + 1), last column reward.
        penalty: MOPO uncertainty, max over elites of the L2 norm of member_std (B,).
        member_mean: predicted mean of every elite member (n_elites, B, n_s + 1): the state delta
            s' - s, last column the reward (what `uncertainty_penalty`'s disagreement kind reads;
            None only in a prediction built by hand without it).
    """

    next_obs: Any
    reward: Any
    next_obs_mean: Any
    reward_mean: Any
    member_std: Any
    penalty: Any
    member_mean: Any = None


@dataclass
class FitReport:
    """What `EnsembleDynamics.fit` did."""

    epochs: int
    gradient_steps: int
    seconds: float
    holdout_mse: list[float]
    elites: list[int]
    train_size: int
    holdout_size: int
    history: list[dict[str, float]] = field(default_factory=list)


def _check_2d(name: str, array: np.ndarray | torch.Tensor, columns: int | None = None) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2:
        raise ValueError(f"{name} must be 2-D (N, dim), got shape {array.shape}")
    if columns is not None and array.shape[1] != columns:
        raise ValueError(f"{name} must have {columns} columns, got {array.shape[1]}")
    if not np.issubdtype(array.dtype, np.number):
        raise TypeError(f"{name} must be numeric, got dtype {array.dtype}")
    return array


def _check_mask(name: str, mask: Any, shape: tuple[int, ...]) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise ValueError(f"{name} must have shape {shape} (inputs n_s + n_a, outputs n_s), got {mask.shape}")
    if mask.dtype != bool:
        if not np.all(np.isin(mask, (0, 1))):
            raise ValueError(f"{name} must be boolean or 0/1, got values {np.unique(mask)[:5]}")
        mask = mask.astype(bool)
    return mask


def _mlp_parameters(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> int:
    widths = (in_dim, *hidden, out_dim)
    return sum(widths[k] * widths[k + 1] + widths[k + 1] for k in range(len(widths) - 1))


def matched_per_output_width(in_dim: int, out_dim: int, hidden_dims: tuple[int, ...]) -> int:
    """Widest per-output hidden width w whose `out_dim` networks (in_dim -> w x len(hidden_dims)
    -> mean and log-variance) hold at most the parameters of one shared network (in_dim ->
    hidden_dims -> 2 out_dim), so a causal model and a plain one compare at equal capacity.
    """
    hidden_dims = tuple(int(h) for h in hidden_dims)
    budget = _mlp_parameters(in_dim, hidden_dims, 2 * out_dim)
    width = 1
    while out_dim * _mlp_parameters(in_dim, (width + 1,) * len(hidden_dims), 2) <= budget:
        width += 1
    return width


def holdout_strata(rewards: np.ndarray, terminals: np.ndarray | None = None) -> np.ndarray:
    """The stratum of every transition for the "stratified" holdout split, (N,) int in 0..3.

    Bit 0: terminal (``terminals`` nonzero; absent = none). Bit 1: a reward outside Tukey's
    far-out fences [Q1 - 3 IQR, Q3 + 3 IQR] of ``rewards``. Rare rewards and episode ends are few
    and far from the rest, so the rows that hold them dominate a validation MSE wherever they land.
    """
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    q1, q3 = np.percentile(rewards, [25.0, 75.0])
    spread = FAR_OUT_FENCE * (q3 - q1)
    strata = 2 * ((rewards < q1 - spread) | (rewards > q3 + spread)).astype(np.int64)
    if terminals is not None:
        strata += np.asarray(terminals).reshape(-1) != 0
    return strata


def split_holdout(
    n_rows: int, holdout: int, seed: int, strata: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, holdout rows) of ``n_rows`` transitions, ``holdout`` of them held out.

    Both splits walk one seeded permutation. Without ``strata`` the holdout is its first
    ``holdout`` rows (the "random" split). With ``strata`` (one label per row) stratum s of n_s rows
    gets holdout * n_s / n_rows holdout rows rounded by largest remainders (so they sum to
    ``holdout``; each stratum's count is its share rounded either way), taken in permutation order.
    A single stratum therefore gives exactly the random split.
    """
    perm = np.random.default_rng(seed).permutation(n_rows)
    if strata is None:
        return perm[holdout:], perm[:holdout]
    labels = np.asarray(strata).reshape(-1)
    if labels.shape[0] != n_rows:
        raise ValueError(f"strata has {labels.shape[0]} labels for {n_rows} rows")
    labels = labels[perm]
    values, counts = np.unique(labels, return_counts=True)
    share = counts * holdout / n_rows
    take = np.floor(share).astype(np.int64)
    # Ties in the remainder go to the stratum of the smaller label (np.unique sorts them).
    order = np.argsort(-(share - take), kind="stable")
    take[order[: holdout - int(take.sum())]] += 1
    held = np.zeros(n_rows, dtype=bool)
    for value, count in zip(values, take, strict=True):
        held[np.flatnonzero(labels == value)[:count]] = True
    return perm[~held], perm[held]


class EnsembleDynamics(nn.Module):
    """A probabilistic ensemble over (delta state, reward), plain (``mask=None``) or causal.

    Args:
        obs_dim: n_s.
        act_dim: n_a.
        config: `WorldModelConfig`.
        mask: causal mask (n_s + n_a, n_s), row = input, column = output; None = plain shared model.
        reward_mask: inputs (n_s + n_a,) the reward network sees (causal model only; None = all).
        seed: seeds the initialisation, the bootstrap batches and the sampling generator.
        device: torch device.
    """

    # Buffers registered in __init__ (declared so they type as tensors, not `Tensor | Module`);
    # input_masks exists only in the causal (per-output) architecture.
    input_masks: torch.Tensor
    input_mean: torch.Tensor
    input_std: torch.Tensor
    elites: torch.Tensor

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: WorldModelConfig | None = None,
        mask: np.ndarray | None = None,
        reward_mask: np.ndarray | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ):
        super().__init__()
        if obs_dim < 1 or act_dim < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got {obs_dim}, {act_dim}")
        self.config = config or WorldModelConfig()
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.in_dim = self.obs_dim + self.act_dim
        self.out_dim = self.obs_dim + 1
        self.seed = int(seed)
        self.device = torch.device(device)
        cfg = self.config
        n_layers = len(cfg.hidden_dims)

        self.per_output_width = (
            matched_per_output_width(self.in_dim, self.out_dim, cfg.hidden_dims)
            if cfg.per_output_capacity == "match_shared"
            else cfg.per_output_hidden_dim
        )
        if mask is None:
            if reward_mask is not None:
                raise ValueError("reward_mask needs a causal mask (the plain model has no per-output networks)")
            self.architecture: Literal["shared", "per_output"] = "shared"
            self.mask = None
            self.reward_mask = None
            self.network = BatchedMLP(
                cfg.ensemble_size, self.in_dim, cfg.hidden_dims, 2 * self.out_dim, cfg.weight_decays
            )
        else:
            self.architecture = "per_output"
            self.mask = _check_mask("mask", mask, (self.in_dim, self.obs_dim))
            self.reward_mask = (
                np.ones(self.in_dim, dtype=bool)
                if reward_mask is None
                else _check_mask("reward_mask", reward_mask, (self.in_dim,))
            )
            input_masks = np.zeros((self.out_dim, self.in_dim), dtype=np.float32)
            input_masks[: self.obs_dim] = self.mask.T
            # Delta targets: s'_j - s_j depends on s_j whatever the learned structure says.
            input_masks[np.arange(self.obs_dim), np.arange(self.obs_dim)] = 1.0
            input_masks[self.obs_dim] = self.reward_mask
            self.register_buffer("input_masks", torch.from_numpy(input_masks))
            width = (self.per_output_width,) * n_layers
            self.network = BatchedMLP(cfg.ensemble_size * self.out_dim, self.in_dim, width, 2, cfg.weight_decays)

        self.max_logvar = nn.Parameter(torch.full((self.out_dim,), cfg.init_max_logvar))
        self.min_logvar = nn.Parameter(torch.full((self.out_dim,), cfg.init_min_logvar))
        self.register_buffer("input_mean", torch.zeros(self.in_dim))
        self.register_buffer("input_std", torch.ones(self.in_dim))
        self.register_buffer("elites", torch.arange(cfg.num_elites))
        self._init_generator = torch.Generator().manual_seed(self.seed)
        self.network.reset_parameters(self._init_generator)
        self.sample_generator = torch.Generator(device=self.device).manual_seed(self.seed + 1)
        self.to(self.device)

    # ----------------------------------------------------------------------------------------
    # forward
    def forward_normalized(
        self, x: torch.Tensor, members: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and bounded log-variance for standardised inputs.

        x: (M, B, n_x) with M = ensemble_size, or M = len(members) when ``members`` selects a
        subset (e.g. the elites); returns mean, logvar of shape (M, B, n_s + 1).
        """
        n_members = x.shape[0]
        if self.architecture == "shared":
            out = self.network(x, members)
            mean, logvar = out[..., : self.out_dim], out[..., self.out_dim :]
        else:
            groups = self.out_dim
            batch = x.shape[1]
            index = None
            if members is not None:
                # Member e owns networks e * G .. e * G + G - 1.
                index = (members[:, None] * groups + torch.arange(groups, device=members.device)).reshape(-1)
            # (M, 1, B, n_x) * (1, G, 1, n_x): network (e, j) sees only its parents.
            xg = x.unsqueeze(1) * self.input_masks[None, :, None, :]
            out = self.network(xg.reshape(n_members * groups, batch, self.in_dim), index)
            out = out.view(n_members, groups, batch, 2).permute(0, 2, 1, 3)
            mean, logvar = out[..., 0], out[..., 1]
        # Soft clamp between the learned bounds (MBPO / MOPO).
        logvar = self.max_logvar - nn.functional.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + nn.functional.softplus(logvar - self.min_logvar)
        return mean, logvar

    def normalize(self, inputs: torch.Tensor) -> torch.Tensor:
        return (inputs - self.input_mean) / self.input_std

    def forward(
        self, obs: torch.Tensor, act: torch.Tensor, members: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Members (all, or ``members``) on one raw batch (B, n_s), (B, n_a) -> mean, logvar (M, B, n_s + 1)."""
        x = self.normalize(torch.cat([obs, act], dim=-1))
        count = self.config.ensemble_size if members is None else members.shape[0]
        return self.forward_normalized(x.unsqueeze(0).expand(count, -1, -1), members)

    # ----------------------------------------------------------------------------------------
    # training
    def _loss(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        mean, logvar = self.forward_normalized(x)
        inv_var = torch.exp(-logvar)
        # Gaussian NLL per member (mean over batch and outputs), summed over members.
        nll = (((mean - y) ** 2) * inv_var).mean(dim=(1, 2)) + logvar.mean(dim=(1, 2))
        loss = nll.sum() + self.network.decay_loss()
        return loss + self.config.logvar_bound_coef * (self.max_logvar.sum() - self.min_logvar.sum())

    @torch.no_grad()
    def _holdout_mse(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        ens = self.config.ensemble_size
        total = torch.zeros(ens, device=self.device)
        for start in range(0, x.shape[0], 4096):
            xb = x[start : start + 4096].unsqueeze(0).expand(ens, -1, -1)
            mean, _ = self.forward_normalized(xb)
            total += ((mean - y[start : start + 4096]) ** 2).sum(dim=(1, 2))
        return total / (x.shape[0] * self.out_dim)

    def _member_params(self) -> list[tuple[torch.Tensor, int]]:
        """Each network parameter with its number of rows per member (to snapshot members)."""
        rows = 1 if self.architecture == "shared" else self.out_dim
        params: list[tuple[torch.Tensor, int]] = []
        for module in self.network.layers:
            # nn.ModuleList types its items as Module; every layer of a BatchedMLP is a BatchedLinear.
            layer = cast(BatchedLinear, module)
            params.append((layer.weight, rows))
            params.append((layer.bias, rows))
        return params

    def fit(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray,
        rewards: np.ndarray,
        progress: bool = False,
        checkpoint: str | os.PathLike[str] | None = None,
        resume: bool = False,
        terminals: np.ndarray | None = None,
    ) -> FitReport:
        """Train all members with early stopping on a holdout split; pick the elites.

        Arrays are (N, n_s), (N, n_a), (N, n_s), (N,). Non-finite values are an error (drop
        transitions without a next state before calling).

        terminals: (N,) episode-end flags (0/1 or bool). Only the "stratified" holdout split reads
            them (`holdout_strata`); the model never sees them.

        checkpoint: a file the fit writes atomically at the end of every epoch (weights, optimiser,
            best-member snapshot, bootstrap generator, counters), so a killed fit loses at most the
            epoch it was in. resume: continue from ``checkpoint`` when it exists; the result is then
            bit-identical to an uninterrupted fit. A checkpoint of another fit (other settings,
            mask, seed or data) is refused with a ValueError naming what differs.
        """
        obs = _check_2d("observations", observations, self.obs_dim)
        act = _check_2d("actions", actions, self.act_dim)
        nxt = _check_2d("next_observations", next_observations, self.obs_dim)
        rew = np.asarray(rewards, dtype=np.float64).reshape(-1)
        n = obs.shape[0]
        if not (act.shape[0] == nxt.shape[0] == rew.shape[0] == n):
            raise ValueError(
                f"observations, actions, next_observations, rewards must have the same length, got "
                f"{n}, {act.shape[0]}, {nxt.shape[0]}, {rew.shape[0]}"
            )
        for name, arr in (("observations", obs), ("actions", act), ("next_observations", nxt), ("rewards", rew)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains non-finite values; drop those transitions before fit")
        if terminals is not None:
            terminals = np.asarray(terminals).reshape(-1)
            if terminals.shape[0] != n:
                raise ValueError(f"terminals must have one flag per transition ({n}), got {terminals.shape[0]}")
            if not np.all(np.isin(terminals, (0, 1))):
                raise ValueError(f"terminals must be boolean or 0/1, got values {np.unique(terminals)[:5]}")
        cfg = self.config
        holdout = min(int(n * cfg.holdout_ratio), cfg.max_holdout)
        if n - holdout < 2 or holdout < 1:
            raise ValueError(f"need at least a few transitions to fit a world model, got {n}")
        inputs = np.concatenate([obs, act], axis=1).astype(np.float32)
        targets = np.concatenate([nxt - obs, rew[:, None]], axis=1).astype(np.float32)
        strata = holdout_strata(rew, terminals) if cfg.holdout_split == "stratified" else None
        train_idx, hold_idx = split_holdout(n, holdout, self.seed, strata)
        x_train = torch.from_numpy(inputs[train_idx]).to(self.device)
        y_train = torch.from_numpy(targets[train_idx]).to(self.device)
        with torch.no_grad():
            self.input_mean.copy_(x_train.mean(0))
            # A constant input column (std 0) is left unscaled instead of divided by zero.
            std = x_train.std(0)
            self.input_std.copy_(torch.where(std < 1e-12, torch.ones_like(std), std))
        x_train = self.normalize(x_train)
        x_hold = self.normalize(torch.from_numpy(inputs[hold_idx]).to(self.device))
        y_hold = torch.from_numpy(targets[hold_idx]).to(self.device)

        # foreach: the same per-tensor Adam arithmetic, batched over the parameter tensors.
        optimizer = torch.optim.Adam(self.parameters(), lr=cfg.learning_rate, foreach=True)
        ens, n_train = cfg.ensemble_size, x_train.shape[0]
        identity = self._fit_identity(inputs, targets, strata) if checkpoint is not None else {}
        if resume and checkpoint is not None and Path(checkpoint).is_file():
            state = self._load_fit_checkpoint(Path(checkpoint), identity, optimizer)
            best, snapshot = state["best"], state["snapshot"]
            epochs_since_update, epoch, steps = state["epochs_since_update"], state["epoch"], state["steps"]
            history, finished, prior_seconds = state["history"], state["finished"], state["seconds"]
        else:
            best = self._holdout_mse(x_hold, y_hold).cpu()
            snapshot = [p.detach().clone() for p, _ in self._member_params()]
            epochs_since_update, epoch, steps = 0, 0, 0
            history, finished, prior_seconds = [], False, 0.0
        start = time.perf_counter() - prior_seconds
        # One log line now and then off a terminal (a run's log, CI), tqdm on one.
        bar = progress_bar(
            cfg.max_epochs or 0, f"world model ({self.architecture})", enabled=progress, unit="epoch", initial=epoch
        )
        while not finished:
            self.train()
            # Bootstrap: every member draws its own resample of the training split.
            boot = torch.randint(n_train, (ens, n_train), generator=self._init_generator).to(self.device)
            losses = []
            for b in range(0, n_train, cfg.batch_size):
                idx = boot[:, b : b + cfg.batch_size]
                loss = self._loss(x_train[idx], y_train[idx])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                steps += 1
                losses.append(loss.detach())
            self.eval()
            epoch += 1
            mse = self._holdout_mse(x_hold, y_hold).cpu()
            improved = (best - mse) / best.clamp_min(1e-12) > cfg.improvement_threshold
            if improved.any():
                best = torch.where(improved, mse, best)
                members = torch.nonzero(improved).flatten().tolist()
                with torch.no_grad():
                    for (param, rows), saved in zip(self._member_params(), snapshot, strict=True):
                        for m in members:
                            saved[m * rows : (m + 1) * rows] = param[m * rows : (m + 1) * rows]
                epochs_since_update = 0
            else:
                epochs_since_update += 1
            # One conversion per epoch instead of one synchronising .item() per step (same floats).
            train_loss = float(np.mean(torch.stack(losses).tolist()))
            history.append({"epoch": epoch, "train_loss": train_loss, "holdout_mse": float(mse.mean())})
            bar.update(1)
            bar.set_postfix(holdout_mse=f"{float(mse.mean()):.4g}")
            elapsed = time.perf_counter() - start
            finished = (
                epochs_since_update >= cfg.max_epochs_since_update
                or (cfg.max_epochs is not None and epoch >= cfg.max_epochs)
                or (cfg.max_gradient_steps is not None and steps >= cfg.max_gradient_steps)
                or (cfg.max_train_seconds is not None and elapsed >= cfg.max_train_seconds)
            )
            if checkpoint is not None:
                # Saved with the stop decision, so a resume after the last epoch trains no further.
                from focus_rs.utils.checkpoint import atomic_save

                atomic_save(
                    {
                        "identity": identity,
                        "epoch": epoch,
                        "steps": steps,
                        "epochs_since_update": epochs_since_update,
                        "finished": finished,
                        "seconds": elapsed,
                        "history": history,
                        "best": best,
                        "snapshot": snapshot,
                        "weights": {k: v.detach().cpu() for k, v in self.state_dict().items()},
                        "optimizer": optimizer.state_dict(),
                        "bootstrap_generator": self._init_generator.get_state(),
                    },
                    checkpoint,
                )
        bar.close()
        with torch.no_grad():
            for (param, _), saved in zip(self._member_params(), snapshot, strict=True):
                param.copy_(saved)
        mse = self._holdout_mse(x_hold, y_hold).cpu()
        elites = torch.argsort(mse)[: cfg.num_elites]
        self.elites.copy_(elites.to(self.elites.device))
        return FitReport(
            epochs=epoch,
            gradient_steps=steps,
            seconds=time.perf_counter() - start,
            holdout_mse=[float(v) for v in mse],
            elites=[int(e) for e in elites],
            train_size=n_train,
            holdout_size=holdout,
            history=history,
        )

    def _fit_identity(self, inputs: np.ndarray, targets: np.ndarray, strata: np.ndarray | None) -> dict[str, Any]:
        """What makes two fits the same fit: settings, masks, seed and the data (a sha256).

        Settings at their `_IDENTITY_DEFAULTS_OMITTED` value are left out, and the strata out of the
        data, so a checkpoint written before the split was a setting still resumes.
        """
        import hashlib

        digest = hashlib.sha256()
        for array in (inputs, targets) if strata is None else (inputs, targets, strata):
            digest.update(np.ascontiguousarray(array).tobytes())
        config = json.loads(json.dumps(asdict(self.config)))
        for key, value in _IDENTITY_DEFAULTS_OMITTED.items():
            if config[key] == value:
                del config[key]
        return {
            "config": config,
            "architecture": self.architecture,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "seed": self.seed,
            "mask": None if self.mask is None else self.mask.astype(int).tolist(),
            "reward_mask": None if self.reward_mask is None else self.reward_mask.astype(int).tolist(),
            "data_rows": int(inputs.shape[0]),
            "data_sha256": digest.hexdigest(),
        }

    def _load_fit_checkpoint(
        self, path: Path, identity: dict[str, Any], optimizer: torch.optim.Optimizer
    ) -> dict[str, Any]:
        """Restore a fit checkpoint into this model and `optimizer`; the loop counters are returned."""
        from focus_rs.utils.checkpoint import load_checkpoint

        keys = ("identity", "epoch", "steps", "epochs_since_update", "finished", "seconds", "history", "best")
        state = load_checkpoint(path, (*keys, "snapshot", "weights", "optimizer", "bootstrap_generator"))
        saved = state["identity"]
        differing = sorted(k for k in identity if saved.get(k) != identity[k]) if isinstance(saved, dict) else ["all"]
        if differing:
            detail = ", ".join(differing)
            if "config" in differing:
                default = _IDENTITY_DEFAULTS_OMITTED
                changes = _dict_differences({**default, **saved["config"]}, {**default, **identity["config"]})
                detail += f" (world_model settings: {changes})"
            raise ValueError(
                f"world-model fit checkpoint {path} belongs to another fit: {detail} differ; delete it to fit afresh"
            )
        self.load_weights(state["weights"], source=str(path))
        optimizer.load_state_dict(state["optimizer"])
        self._init_generator.set_state(state["bootstrap_generator"])
        state["snapshot"] = [t.to(self.device) for t in state["snapshot"]]
        return state

    # ----------------------------------------------------------------------------------------
    # prediction
    @torch.no_grad()
    def step(self, obs: torch.Tensor, act: torch.Tensor) -> Prediction:
        """One model step on torch tensors (B, n_s), (B, n_a); samples from random elite members."""
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape (B, {self.obs_dim}), got {tuple(obs.shape)}")
        if act.ndim != 2 or act.shape[1] != self.act_dim or act.shape[0] != obs.shape[0]:
            raise ValueError(f"act must have shape ({obs.shape[0]}, {self.act_dim}), got {tuple(act.shape)}")
        self.eval()
        mean, logvar = self.forward(obs, act, self.elites)
        std = torch.exp(0.5 * logvar)
        batch = obs.shape[0]
        choice = torch.randint(mean.shape[0], (batch,), generator=self.sample_generator, device=self.device)
        rows = torch.arange(batch, device=self.device)
        noise = torch.randn(mean.shape[1:], generator=self.sample_generator, device=self.device)
        sample = mean[choice, rows] + std[choice, rows] * noise
        avg = mean.mean(0)
        return Prediction(
            next_obs=obs + sample[:, : self.obs_dim],
            reward=sample[:, -1],
            next_obs_mean=obs + avg[:, : self.obs_dim],
            reward_mean=avg[:, -1],
            member_std=std,
            penalty=uncertainty_penalty(std, self.obs_dim),
            member_mean=mean,
        )

    def predict(self, obs: np.ndarray | torch.Tensor, act: np.ndarray | torch.Tensor) -> Prediction:
        """`step` for numpy or torch inputs; numpy in gives numpy (float32) out."""
        if isinstance(obs, torch.Tensor):
            return self.step(
                obs.to(self.device, torch.float32), torch.as_tensor(act, dtype=torch.float32, device=self.device)
            )
        obs_t = torch.as_tensor(_check_2d("obs", obs, self.obs_dim), dtype=torch.float32, device=self.device)
        act_t = torch.as_tensor(_check_2d("act", act, self.act_dim), dtype=torch.float32, device=self.device)
        pred = self.step(obs_t, act_t)
        return Prediction(**{k: getattr(pred, k).cpu().numpy() for k in asdict(pred)})

    # ----------------------------------------------------------------------------------------
    # persistence
    def metadata(self) -> dict[str, Any]:
        """The JSON side of `save`: config, shapes, masks, elites."""
        return {
            "format_version": FORMAT_VERSION,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "architecture": self.architecture,
            "seed": self.seed,
            "config": asdict(self.config),
            "mask": None if self.mask is None else self.mask.astype(int).tolist(),
            "reward_mask": None if self.reward_mask is None else self.reward_mask.astype(int).tolist(),
            "elites": [int(e) for e in self.elites.cpu()],
        }

    def save(self, directory: str | os.PathLike[str]) -> Path:
        """Write weights (``weights.pt``) and config + mask (``model.json``) atomically into directory."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        atomic_write_with(directory / _WEIGHTS_FILE, lambda f: torch.save(state, f))
        text = json.dumps(self.metadata(), indent=2).encode()
        atomic_write_with(directory / _META_FILE, lambda f: f.write(text))
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike[str], device: str | torch.device = "cpu") -> EnsembleDynamics:
        """Rebuild a model saved by `save`; a shape or key mismatch is a ValueError naming it."""
        directory = Path(directory)
        meta_path, weights_path = directory / _META_FILE, directory / _WEIGHTS_FILE
        for path in (meta_path, weights_path):
            if not path.is_file():
                raise FileNotFoundError(
                    f"world model file {path} not found (expected {_META_FILE} and {_WEIGHTS_FILE})"
                )
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise ValueError(f"{meta_path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
        except json.JSONDecodeError as exc:
            raise ValueError(f"{meta_path} is not valid JSON ({exc})") from exc
        if not isinstance(meta, dict):
            raise ValueError(f"{meta_path} holds a JSON {type(meta).__name__}, expected an object")
        missing = {"format_version", "obs_dim", "act_dim", "config", "mask", "reward_mask", "seed"} - set(meta)
        if missing:
            raise ValueError(f"{meta_path} lacks key(s) {sorted(missing)}")
        if meta["format_version"] != FORMAT_VERSION:
            raise ValueError(f"{meta_path}: format_version {meta['format_version']}, this code reads {FORMAT_VERSION}")
        try:
            config = WorldModelConfig.from_dict(meta["config"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{meta_path}: {exc}") from exc
        mask = None if meta["mask"] is None else np.asarray(meta["mask"], dtype=bool)
        reward_mask = None if meta["reward_mask"] is None else np.asarray(meta["reward_mask"], dtype=bool)
        model = cls(meta["obs_dim"], meta["act_dim"], config, mask, reward_mask, seed=meta["seed"], device=device)
        try:
            state = torch.load(weights_path, map_location=model.device, weights_only=True)
        except Exception as exc:  # torch raises several types for truncated/corrupt files
            raise ValueError(f"{weights_path} could not be read ({type(exc).__name__}: {exc})") from exc
        model.load_weights(state, source=str(weights_path))
        return model

    def load_weights(self, state: dict[str, torch.Tensor], source: str = "state dict") -> None:
        """Load a state dict after checking every key and shape; lists all mismatches."""
        own = self.state_dict()
        problems = [f"missing {k} {tuple(v.shape)}" for k, v in own.items() if k not in state]
        problems += [f"unexpected {k}" for k in state if k not in own]
        problems += [
            f"{k}: saved {tuple(state[k].shape)}, model {tuple(v.shape)}"
            for k, v in own.items()
            if k in state and tuple(state[k].shape) != tuple(v.shape)
        ]
        if problems:
            raise ValueError(f"{source} does not match this world model: " + "; ".join(problems))
        self.load_state_dict(state)


def _dict_differences(saved: dict[str, Any], wanted: dict[str, Any]) -> str:
    """'key saved -> wanted' for the keys whose values differ."""
    keys = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
    return ", ".join(f"{k} {saved.get(k)!r} -> {wanted.get(k)!r}" for k in keys)


PENALTY_SOURCES = ("all", "state")
PENALTY_KINDS = ("max_aleatoric", "max_pairwise_diff")


def uncertainty_penalty(
    member_std: Any,
    obs_dim: int,
    source: str = "all",
    kind: str = "max_aleatoric",
    member_mean: Any = None,
) -> Any:
    """The MOPO uncertainty penalty of B predictions, over ``source``'s outputs, of the given ``kind``.

    member_std, member_mean: (M, B, n_s + 1) predicted stds and means of the M (elite) members, the
    last column the reward's; torch tensors or numpy arrays (numpy in gives float32 numpy out).
    source: "all" (every output) or "state" (the n_s state outputs only). kind (the names of Lu et
    al. 2021, "Revisiting design choices in offline model-based RL"):

    * "max_aleatoric" (MOPO's): max over members of the L2 norm of the predicted std.
    * "max_pairwise_diff": max over member pairs (i, j) of ||mean_i - mean_j||, the members'
      disagreement (MOReL's discrepancy); needs ``member_mean``. Each member's std measures the
      noise it saw in the data, which need not grow off the data; where the members were never
      fitted their means part.

    Returns (B,). `Prediction.penalty` ("all", "max_aleatoric") and the MOPO trainer's penalised
    rewards both come from here, so what is tested is what the trainer applies.
    """
    if source not in PENALTY_SOURCES:
        raise ValueError(f"penalty source must be one of {PENALTY_SOURCES}, got {source!r}")
    if kind not in PENALTY_KINDS:
        raise ValueError(f"penalty kind must be one of {PENALTY_KINDS}, got {kind!r}")
    as_numpy = not isinstance(member_std, torch.Tensor)
    std = torch.from_numpy(np.asarray(member_std, dtype=np.float32)) if as_numpy else member_std
    if std.ndim != 3 or std.shape[2] != obs_dim + 1:
        raise ValueError(f"member_std must be (members, B, obs_dim + 1 = {obs_dim + 1}), got {tuple(std.shape)}")
    columns = obs_dim if source == "state" else obs_dim + 1
    if kind == "max_aleatoric":
        penalty = torch.linalg.vector_norm(std[:, :, :columns], dim=2).amax(dim=0)
    else:
        if member_mean is None:
            raise ValueError("penalty kind 'max_pairwise_diff' needs member_mean (the members' predicted means)")
        mean = (
            member_mean
            if isinstance(member_mean, torch.Tensor)
            else torch.from_numpy(np.asarray(member_mean, dtype=np.float32))
        )
        if tuple(mean.shape) != tuple(std.shape):
            raise ValueError(f"member_mean must have member_std's shape {tuple(std.shape)}, got {tuple(mean.shape)}")
        first, second = torch.triu_indices(mean.shape[0], mean.shape[0], offset=1, device=mean.device)
        if first.numel() == 0:  # one member never disagrees with itself
            penalty = torch.zeros(mean.shape[1], dtype=mean.dtype, device=mean.device)
        else:
            gaps = mean[first, :, :columns] - mean[second, :, :columns]
            penalty = torch.linalg.vector_norm(gaps, dim=2).amax(dim=0)
    return penalty.numpy() if as_numpy else penalty


def ones_mask(obs_dim: int, act_dim: int) -> np.ndarray:
    """The all-ones mask (plain MOPO through the causal architecture)."""
    return np.ones((obs_dim + act_dim, obs_dim), dtype=bool)


__all__ = [
    "HOLDOUT_SPLITS",
    "PENALTY_KINDS",
    "PENALTY_SOURCES",
    "EnsembleDynamics",
    "FitReport",
    "Prediction",
    "WorldModelConfig",
    "holdout_strata",
    "matched_per_output_width",
    "ones_mask",
    "split_holdout",
    "uncertainty_penalty",
]
