"""The agent's networks: the twin soft Q-functions and the squashed Gaussian actor, plain ReLU MLPs.

The two critics are one batched module (:class:`_EnsembleLinear`: one ``baddbmm`` per layer for both).
:func:`mlp_forward` and :func:`mlp_backward` are the forward pass with its caches and the hand-written backward
pass that :meth:`atomlib.agent.sac.SACAgent.update` uses instead of autograd.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

__all__ = ["LOG2", "Actor", "TwinQ", "mlp_backward", "mlp_forward"]

LOG2 = math.log(2.0)


def _uniform_(t: torch.Tensor, bound: float, gen: torch.Generator) -> None:
    with torch.no_grad():
        t.uniform_(-bound, bound, generator=gen)


class _EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: x (E, B, in) → (E, B, out)."""

    def __init__(self, n: int, d_in: int, d_out: int, gen: torch.Generator) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out))
        # nn.Linear's default initialisation (U(±1/√fan_in) for weight and bias), drawn from the agent's generator.
        _uniform_(self.weight, 1.0 / math.sqrt(d_in), gen)
        _uniform_(self.bias, 1.0 / math.sqrt(d_in), gen)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class _MLP(nn.Module):
    """E parallel MLPs with ReLU between the layers."""

    def __init__(self, n: int, sizes: list[int], gen: torch.Generator) -> None:
        super().__init__()
        self.layers = nn.ModuleList(_EnsembleLinear(n, a, b, gen) for a, b in itertools.pairwise(sizes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


def mlp_forward(layers, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Forward through ensemble linear layers with ReLU between; returns the output and each layer's input."""
    acts = []
    for i, layer in enumerate(layers):
        acts.append(x)
        x = torch.baddbmm(layer.bias, x, layer.weight)
        if i < len(layers) - 1:
            x = torch.relu_(x)
    return x, acts


def mlp_backward(layers, acts: list[torch.Tensor], g: torch.Tensor, *, param_grads: bool = True,
                  input_grad: bool = False) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor | None]:
    """Backpropagate dL/d(output) ``g`` (E, R, out) through :func:`mlp_forward`'s layers.

    Returns [(dL/dW, dL/db)] per layer (empty unless ``param_grads``) and dL/d(input) (None unless
    ``input_grad``).
    """
    grads: list[tuple[torch.Tensor, torch.Tensor]] = []
    for i in range(len(layers) - 1, -1, -1):
        a = acts[i]
        if param_grads:
            grads.append((torch.bmm(a.transpose(1, 2), g), g.sum(1, keepdim=True)))
        if i > 0:
            # ReLU's backward: pass the gradient where the layer's output a was > 0 (one fused kernel).
            g = torch.ops.aten.threshold_backward(torch.bmm(g, layers[i].weight.transpose(1, 2)), a, 0.0)
        elif input_grad:
            return grads[::-1], torch.bmm(g, layers[i].weight.transpose(1, 2))
    return grads[::-1], None


class TwinQ(nn.Module):
    """The two soft Q-functions (clipped double-Q), evaluated together. Returns (2, B)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: tuple[int, ...], gen: torch.Generator) -> None:
        super().__init__()
        self.net = _MLP(2, [state_dim + action_dim, *hidden, 1], gen)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([state, action], dim=-1)
        return self.net(x.unsqueeze(0).expand(2, -1, -1)).squeeze(-1)


class Actor(nn.Module):
    """Squashed Gaussian policy: a = tanh(u), u ~ N(μ(s), σ(s)²), in [−1, 1]^action_dim."""

    def __init__(self, state_dim: int, action_dim: int, hidden: tuple[int, ...], log_std_bounds: tuple[float, float],
                 gen: torch.Generator) -> None:
        super().__init__()
        self.net = _MLP(1, [state_dim, *hidden, 2 * action_dim], gen)
        self.action_dim = action_dim
        self.log_std_min, self.log_std_max = log_std_bounds

    def forward(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(state.unsqueeze(0)).squeeze(0)
        mean, log_std = out.split(self.action_dim, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, state: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample and its log-probability (tanh change of variables), (B, A) and (B,)."""
        mean, log_std = self(state)
        std = log_std.exp()
        eps = torch.randn(mean.shape, generator=gen, dtype=mean.dtype)
        u = mean + std * eps
        # log N(u; μ, σ) − Σ log(1 − tanh²u), the latter as 2(log 2 − u − softplus(−2u)) for stability
        # (the form used by SAC's and Stable-Baselines3's implementations).
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2.0 * (LOG2 - u - nn.functional.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), logp
