"""Batched building blocks: many independent MLPs evaluated as one computation.

Every layer holds one weight matrix per network, shape (N, in, out), and applies all N of them
with one batched product (`torch.bmm`, then the bias), so an ensemble of E members (or E * G
per-output networks of the causal model) costs one kernel call per layer instead of a Python loop.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import nn


class BatchedLinear(nn.Module):
    """N independent affine maps: (N, B, in) -> (N, B, out).

    Args:
        num_networks: N, the number of independent networks.
        in_features: input width.
        out_features: output width.
        weight_decay: L2 coefficient of this layer (used by `decay_loss`).
    """

    def __init__(self, num_networks: int, in_features: int, out_features: int, weight_decay: float = 0.0):
        super().__init__()
        self.num_networks = num_networks
        self.in_features = in_features
        self.out_features = out_features
        self.weight_decay = float(weight_decay)
        self.weight = nn.Parameter(torch.empty(num_networks, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(num_networks, 1, out_features))

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Truncated-normal init (std 1 / (2 sqrt(in))), the MBPO/MOPO choice, from `generator`."""
        std = 1.0 / (2.0 * math.sqrt(self.in_features))
        with torch.no_grad():
            w = torch.randn(self.weight.shape, generator=generator) * std
            # Resample-free truncation at 2 std: clamp keeps it deterministic and cheap.
            self.weight.copy_(w.clamp_(-2 * std, 2 * std))
            self.bias.zero_()

    def forward(self, x: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """Apply all networks, or only networks ``index`` (x then has len(index) leading rows)."""
        weight, bias = (self.weight, self.bias) if index is None else (self.weight[index], self.bias[index])
        # The product plus an in-place bias add: the floats of bmm(x, W) + bias without a second
        # (N, B, out) tensor for the sum; bmm's backward needs only x and the weight, so the
        # in-place add on its output is safe for autograd. (baddbmm, which first copies the
        # broadcast bias into a fresh output, gave the same floats on an earlier torch; torch
        # 2.16.0 rounds its narrow outputs differently.)
        return torch.bmm(x, weight).add_(bias)

    def decay_loss(self) -> torch.Tensor:
        """weight_decay * 0.5 * sum of squared weights (biases are not decayed)."""
        return self.weight_decay * 0.5 * self.weight.pow(2).sum()


class BatchedMLP(nn.Module):
    """N independent MLPs with SiLU (Swish) hidden activations, evaluated together.

    Args:
        num_networks: N.
        in_features: input width.
        hidden_dims: hidden widths, one per hidden layer.
        out_features: output width.
        weight_decays: one L2 coefficient per layer (len(hidden_dims) + 1 values).
    """

    def __init__(
        self,
        num_networks: int,
        in_features: int,
        hidden_dims: tuple[int, ...],
        out_features: int,
        weight_decays: tuple[float, ...],
    ):
        super().__init__()
        if len(weight_decays) != len(hidden_dims) + 1:
            raise ValueError(
                f"weight_decays must have len(hidden_dims) + 1 = {len(hidden_dims) + 1} values, "
                f"got {len(weight_decays)}"
            )
        widths = (in_features, *hidden_dims, out_features)
        self.layers = nn.ModuleList(
            BatchedLinear(num_networks, widths[k], widths[k + 1], weight_decays[k]) for k in range(len(widths) - 1)
        )

    def _linear_layers(self) -> list[BatchedLinear]:
        # nn.ModuleList types its items as Module; every item here is a BatchedLinear.
        return [cast(BatchedLinear, layer) for layer in self.layers]

    def reset_parameters(self, generator: torch.Generator) -> None:
        for layer in self._linear_layers():
            layer.reset_parameters(generator)

    def forward(self, x: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """(N, B, in) -> (N, B, out); with ``index`` only those networks run (rollouts use elites)."""
        for layer in self.layers[:-1]:
            x = nn.functional.silu(layer(x, index))
        return self.layers[-1](x, index)

    def decay_loss(self) -> torch.Tensor:
        return sum((layer.decay_loss() for layer in self._linear_layers()), torch.zeros(()))
