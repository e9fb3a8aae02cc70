"""Soft Actor-Critic (Haarnoja et al. 2018, with automatic temperature) in PyTorch.

The agent learns from any batch source: `update` takes a dict of float32 tensors, so MOPO can feed
it batches that mix real and model transitions.

Determinism: network initialisation runs under `torch.random.fork_rng` with `torch.manual_seed(seed)`
(the global torch RNG is restored afterwards), and every sample the agent draws (exploration actions,
reparameterised actions in `update`) comes from the agent's own `torch.Generator`. Two agents built
with the same seed and fed the same batches therefore produce bitwise-identical parameters on the same
machine, torch build and thread count (floating-point reduction order can differ across CPUs, BLAS
builds or `torch.set_num_threads` values, and GPU kernels are not guaranteed deterministic).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

BATCH_KEYS: tuple[str, ...] = ("observations", "actions", "rewards", "next_observations", "terminals")

# Bounds of the actor's log standard deviation (the usual SAC choice; keeps exp() finite).
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


@dataclass
class SACConfig:
    """Hyper-parameters of the SAC agent (defaults: the usual SAC values).

    hidden_sizes: widths of the hidden layers of the actor and of each critic.
    actor_lr, critic_lr, alpha_lr: Adam learning rates.
    gamma: discount factor.
    tau: Polyak rate of the target critics (target <- (1 - tau) target + tau online).
    init_alpha: initial entropy temperature.
    auto_alpha: learn the temperature so the policy entropy tracks `target_entropy`.
    target_entropy: entropy target; None means -|A| (minus the action dimension).
    batch_size: batch size used by the training loop when it samples the replay buffer.
    """

    hidden_sizes: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    init_alpha: float = 1.0
    auto_alpha: bool = True
    target_entropy: float | None = None
    batch_size: int = 256

    def __post_init__(self) -> None:
        self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)
        if not self.hidden_sizes or any(h <= 0 for h in self.hidden_sizes):
            raise ValueError(f"SACConfig.hidden_sizes must be positive widths, got {self.hidden_sizes}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SACConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"SACConfig.gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"SACConfig.tau must be in (0, 1], got {self.tau}")
        if self.batch_size <= 0:
            raise ValueError(f"SACConfig.batch_size must be > 0, got {self.batch_size}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-value form (for checkpoints and logs)."""
        return asdict(self)


def mlp(in_dim: int, out_dim: int, hidden_sizes: tuple[int, ...]) -> nn.Sequential:
    """A ReLU multilayer perceptron."""
    layers: list[nn.Module] = []
    width = in_dim
    for hidden in hidden_sizes:
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class TwinCritic(nn.Module):
    """Two independent Q networks Q1(s, a), Q2(s, a)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, 1, hidden_sizes)
        self.q2 = mlp(obs_dim + act_dim, 1, hidden_sizes)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class SquashedGaussianActor(nn.Module):
    """Gaussian policy squashed by tanh and scaled to the action bounds."""

    # Buffers registered in __init__ (declared so they type as tensors, not `Tensor | Module`).
    action_scale: torch.Tensor
    action_bias: torch.Tensor

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: tuple[int, ...],
        action_low: np.ndarray,
        action_high: np.ndarray,
    ) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, 2 * act_dim, hidden_sizes)
        self.act_dim = act_dim
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(self, obs: torch.Tensor, noise: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Action and its log-probability; `noise` None gives the deterministic (mean) action."""
        mean, log_std = self.trunk(obs).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        pre_tanh = mean if noise is None else mean + std * noise
        squashed = torch.tanh(pre_tanh)
        # log N(pre_tanh; mean, std) minus the log-Jacobian of tanh and of the affine scaling.
        z = (pre_tanh - mean) / std
        log_prob = (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        # log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x)), the numerically stable form.
        log_prob = log_prob - (2.0 * (math.log(2.0) - pre_tanh - nn.functional.softplus(-2.0 * pre_tanh))).sum(-1)
        log_prob = log_prob - torch.log(self.action_scale).sum()
        return squashed * self.action_scale + self.action_bias, log_prob


def _as_bounds(values: Any, act_dim: int, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(values, dtype=np.float64), (act_dim,)).copy()
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


class SACAgent:
    """SAC agent: `act` for environment interaction, `update(batch)` for one gradient step.

    obs_dim, act_dim: observation and action dimensions.
    action_low, action_high: the Box action bounds (scalars or length-act_dim arrays).
    config: hyper-parameters (`SACConfig()` if None).
    seed: seeds the network initialisation and the agent's own sampling generator.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        action_low: Any,
        action_high: Any,
        config: SACConfig | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if obs_dim <= 0 or act_dim <= 0:
            raise ValueError(f"obs_dim and act_dim must be > 0, got {obs_dim}, {act_dim}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.config = config if config is not None else SACConfig()
        self.device = torch.device(device)
        low = _as_bounds(action_low, self.act_dim, "action_low")
        high = _as_bounds(action_high, self.act_dim, "action_high")
        if np.any(high <= low):
            raise ValueError(f"action_high must exceed action_low elementwise, got {low} and {high}")
        self.action_low, self.action_high = low, high
        self.seed = int(seed)
        cfg = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.actor = SquashedGaussianActor(obs_dim, act_dim, cfg.hidden_sizes, low, high).to(self.device)
            self.critic = TwinCritic(obs_dim, act_dim, cfg.hidden_sizes).to(self.device)
            # Its random init is overwritten below, but it must not draw from the global RNG either.
            self.critic_target = TwinCritic(obs_dim, act_dim, cfg.hidden_sizes).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)
        self.target_entropy = float(-self.act_dim if cfg.target_entropy is None else cfg.target_entropy)
        # foreach: one multi-tensor kernel per Adam stage instead of one per parameter tensor; the
        # arithmetic is the per-tensor one (the same operations in the same order), so the
        # parameters are bitwise those of the per-tensor implementation (tested).
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, foreach=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, foreach=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr, foreach=True)
        self._critic_params: list[torch.Tensor] = list(self.critic.parameters())
        self._target_params: list[torch.Tensor] = list(self.critic_target.parameters())
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(self.seed)
        self.num_updates = 0

    # ----------------------------------------------------------------- acting
    @property
    def alpha(self) -> float:
        """Current entropy temperature."""
        return float(self.log_alpha.exp().item())

    def reseed_sampling(self, seed: int) -> None:
        """Restart the agent's sampling generator (e.g. a dataset rollout with its own seed)."""
        self.generator.manual_seed(int(seed))

    def _noise(self, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.randn(shape, generator=self.generator, device=self.device)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) for one observation (obs_dim,) or a batch (N, obs_dim), within the bounds."""
        obs_arr = np.asarray(obs, dtype=np.float32)
        single = obs_arr.ndim == 1
        if obs_arr.shape[-1:] != (self.obs_dim,) or obs_arr.ndim > 2:
            raise ValueError(f"obs must have shape ({self.obs_dim},) or (N, {self.obs_dim}), got {obs_arr.shape}")
        obs_t = torch.as_tensor(obs_arr, device=self.device).reshape(-1, self.obs_dim)
        noise = None if deterministic else self._noise((obs_t.shape[0], self.act_dim))
        action, _ = self.actor(obs_t, noise)
        out = action.cpu().numpy().astype(np.float64)
        # tanh can round to exactly +-1 in float32; clip guards the bounds after scaling.
        out = np.clip(out, self.action_low, self.action_high)
        return out[0] if single else out

    def sample_action_and_log_prob(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action and log-probability (differentiable), from the agent's generator."""
        return self.actor(obs, self._noise((obs.shape[0], self.act_dim)))

    # --------------------------------------------------------------- learning
    def _check_batch(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if not isinstance(batch, Mapping):
            raise TypeError(f"batch must be a dict of tensors, got {type(batch).__name__}")
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"batch lacks keys {missing}; expected {list(BATCH_KEYS)}")
        out: dict[str, torch.Tensor] = {}
        for key in BATCH_KEYS:
            value = batch[key]
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"batch[{key!r}] must be a torch.Tensor, got {type(value).__name__}")
            out[key] = value.to(device=self.device, dtype=torch.float32)
        n = out["observations"].shape[0]
        expected = {
            "observations": (n, self.obs_dim),
            "actions": (n, self.act_dim),
            "rewards": (n,),
            "next_observations": (n, self.obs_dim),
            "terminals": (n,),
        }
        for key, shape in expected.items():
            if tuple(out[key].shape) != shape:
                raise ValueError(f"batch[{key!r}] has shape {tuple(out[key].shape)}, expected {shape}")
        return out

    def update(self, batch: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """One SAC gradient step on `batch` (critics, actor, temperature, then target critics).

        `batch`: dict of float32 tensors observations (N, obs_dim), actions (N, act_dim), rewards (N,),
        next_observations (N, obs_dim), terminals (N,) (1 where the episode terminated, 0 where it
        continues or was only truncated). Returns the losses and diagnostics as floats.
        """
        b = self._check_batch(batch)
        cfg = self.config
        alpha = self.log_alpha.exp().detach()

        with torch.no_grad():
            next_action, next_log_prob = self.sample_action_and_log_prob(b["next_observations"])
            tq1, tq2 = self.critic_target(b["next_observations"], next_action)
            next_value = torch.min(tq1, tq2) - alpha * next_log_prob
            target_q = b["rewards"] + cfg.gamma * (1.0 - b["terminals"]) * next_value
        q1, q2 = self.critic(b["observations"], b["actions"])
        critic_loss = 0.5 * ((q1 - target_q).pow(2).mean() + (q2 - target_q).pow(2).mean())
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        # The actor's gradient flows through the critic; the critic's own gradients are discarded.
        self._set_critic_requires_grad(False)
        action, log_prob = self.sample_action_and_log_prob(b["observations"])
        pq1, pq2 = self.critic(b["observations"], action)
        actor_loss = (alpha * log_prob - torch.min(pq1, pq2)).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self._set_critic_requires_grad(True)

        alpha_loss = torch.zeros((), device=self.device)
        if cfg.auto_alpha:
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optimizer.step()

        with torch.no_grad():
            # target <- (1 - tau) target + tau online, as one multi-tensor operation per stage
            # (elementwise the same multiply and add as a loop over the parameters).
            torch._foreach_mul_(self._target_params, 1.0 - cfg.tau)
            torch._foreach_add_(self._target_params, self._critic_params, alpha=cfg.tau)
            # One transfer for all diagnostics instead of one synchronising .item() each.
            values = torch.stack(
                [
                    critic_loss.detach(),
                    actor_loss.detach(),
                    alpha_loss.detach(),
                    self.log_alpha.exp(),
                    q1.mean(),
                    -log_prob.mean(),
                ]
            ).tolist()
        self.num_updates += 1
        return dict(zip(("critic_loss", "actor_loss", "alpha_loss", "alpha", "q_mean", "entropy"), values, strict=True))

    def _set_critic_requires_grad(self, flag: bool) -> None:
        # A flat parameter list: nn.Module.requires_grad_ walks the module tree on every call.
        for param in self._critic_params:
            param.requires_grad_(flag)

    # ------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training exactly: networks, optimisers, temperature, RNG.

        A deep copy: later updates of this agent do not change it (optimiser state_dicts alone would
        share their moment tensors with the live optimiser).
        """
        return copy.deepcopy(
            {
                "obs_dim": self.obs_dim,
                "act_dim": self.act_dim,
                "action_low": self.action_low.copy(),
                "action_high": self.action_high.copy(),
                "config": self.config.to_dict(),
                "seed": self.seed,
                "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "alpha_optimizer": self.alpha_optimizer.state_dict(),
                "generator": self.generator.get_state(),
                "num_updates": self.num_updates,
            }
        )

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a `state_dict()`; dimensions must match this agent."""
        for key in ("obs_dim", "act_dim"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(f"state_dict {key}={state[key]} does not match the agent's {getattr(self, key)}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(torch.as_tensor(state["log_alpha"]))
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
        # A saved param group carries its own `foreach` flag; keep the multi-tensor path (same values).
        for optimizer in (self.actor_optimizer, self.critic_optimizer, self.alpha_optimizer):
            for group in optimizer.param_groups:
                group["foreach"] = True

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], device: str | torch.device = "cpu") -> SACAgent:
        """Rebuild an agent (config and bounds included) from `state_dict()`."""
        config = SACConfig(**dict(state["config"]))
        agent = cls(
            int(state["obs_dim"]),
            int(state["act_dim"]),
            state["action_low"],
            state["action_high"],
            config,
            seed=int(state["seed"]),
            device=device,
        )
        agent.load_state_dict(state)
        return agent
