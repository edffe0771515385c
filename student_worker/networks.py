"""The SAC networks: a squashed Gaussian policy and an ensemble of Q functions.

Both are plain ReLU MLPs (the paper's (400, 300)). Weights are stored as ``(in, out)``
matrices so that a layer is one ``addmm`` (``x @ W + b``). The Q ensemble stacks its
members' weights along a leading axis, ``(n, in, out)``, so that both critics of the
twin-Q trick run as one batched matrix product per layer (``baddbmm``) instead of two
separate networks: half the operator launches, and one contiguous weight block per layer
for the optimiser.

Mixed precision: ``compute_dtype`` is the dtype of the *hidden-layer* products. Inputs and
weights are cast to it on the fly (the fp32 parameters stay the masters and receive fp32
gradients through the cast), while the output layers run in fp32: a Q value of 100 in
bfloat16 has a resolution of 0.5, far coarser than one step's reward, and rounding the
policy mean/log-std would bias the log-probabilities. Explicit casts are used rather than
``torch.autocast`` for that reason, and because autocast caches the cast weights for the
whole context, which would go stale across an optimiser step.

Initialisation is PyTorch's ``nn.Linear`` default, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``
for weights and biases, drawn from an explicit ``torch.Generator`` so that networks depend
only on the agent's seed, never on the global RNG.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["QEnsemble", "SquashedGaussianActor", "squashed_log_prob"]

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _uniform_(t: Tensor, fan_in: int, generator: torch.Generator) -> Tensor:
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        return t.uniform_(-bound, bound, generator=generator)


def _cast(t: Tensor, dtype: torch.dtype) -> Tensor:
    return t if t.dtype == dtype else t.to(dtype)


class _Layers(nn.Module):
    """``weights[i]``, ``biases[i]`` per layer, plus a plain list of them for the hot path.

    Indexing a ParameterList costs microseconds per access, a lot when acting on one
    observation. Optimisers and ``load_state_dict`` update parameters in place; the list
    is rebuilt after ``Module.to``/``_apply``, which may replace them.
    """

    def __init__(self) -> None:
        super().__init__()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self._layers: list[tuple[Tensor, Tensor]] = []

    def _add_layer(self, w: Tensor, b: Tensor) -> None:
        self.weights.append(nn.Parameter(w))
        self.biases.append(nn.Parameter(b))
        self._layers = list(zip(self.weights, self.biases, strict=True))

    def _apply(self, fn: Any, recurse: bool = True) -> _Layers:
        super()._apply(fn, recurse)
        self._layers = list(zip(self.weights, self.biases, strict=True))
        return self


def squashed_log_prob(eps: Tensor, log_std: Tensor, u: Tensor) -> Tensor:
    """``log pi(a|s)`` of ``a = tanh(u)``, ``u = mean + std * eps`` (SAC paper, App. C, Eq. 21).

    ``log N(u; mean, std) = -eps^2 / 2 - log std - log(2 pi) / 2`` exactly, since
    ``(u - mean) / std = eps``; the tanh change of variables subtracts
    ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``, written in that form because
    ``1 - tanh(u)^2`` underflows to 0 for ``|u| > 9`` in fp32.
    """
    gauss = -0.5 * eps.square() - log_std - _HALF_LOG_2PI
    correction = 2.0 * (_LOG_2 - u - nn.functional.softplus(-2.0 * u))
    return (gauss - correction).sum(dim=-1)


class SquashedGaussianActor(_Layers):
    """pi(a|s) = tanh(N(mean(s), std(s))); one head outputs both mean and log std."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int],
        log_std_bounds: tuple[float, float],
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.log_std_min, self.log_std_max = log_std_bounds
        sizes = [obs_dim, *hidden_sizes, 2 * act_dim]
        for fan_in, fan_out in itertools.pairwise(sizes):
            self._add_layer(
                _uniform_(torch.empty(fan_in, fan_out), fan_in, generator),
                _uniform_(torch.empty(fan_out), fan_in, generator),
            )

    def forward(
        self, obs: Tensor, compute_dtype: torch.dtype = torch.float32
    ) -> tuple[Tensor, Tensor]:
        """Mean and clamped log std of the pre-tanh Gaussian, both fp32, shape (B, act_dim)."""
        *hidden, (w_out, b_out) = self._layers
        x = _cast(obs, compute_dtype)
        for w, b in hidden:
            # In place: addmm's backward needs its inputs, not its output.
            x = torch.addmm(_cast(b, compute_dtype), x, _cast(w, compute_dtype)).relu_()
        out = torch.addmm(b_out, _cast(x, w_out.dtype), w_out)
        mean, log_std = out.split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(
        self,
        obs: Tensor,
        generator: torch.Generator | None,
        compute_dtype: torch.dtype = torch.float32,
    ) -> tuple[Tensor, Tensor]:
        """Reparameterised ``a = tanh(mean + std * eps)`` in [-1, 1] and its log-probability."""
        mean, log_std = self(obs, compute_dtype)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device)
        u = torch.addcmul(mean, log_std.exp(), eps)
        return torch.tanh(u), squashed_log_prob(eps, log_std, u)

    def deterministic(self, obs: Tensor) -> Tensor:
        """The test-time action ``tanh(mean)`` in [-1, 1]."""
        mean, _ = self(obs)
        return torch.tanh(mean)

    def explore(self, obs: Tensor, generator: torch.Generator | None) -> Tensor:
        """A sample ``tanh(mean + std * eps)`` without its log-probability (acting only)."""
        mean, log_std = self(obs)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device)
        return torch.tanh(torch.addcmul(mean, log_std.exp(), eps))


class QEnsemble(_Layers):
    """``n`` independent Q(s, a) MLPs evaluated together (twin Q: ``n = 2``).

    Layer ``i`` holds ``weights[i]`` of shape ``(n, in, out)`` and ``biases[i]`` of shape
    ``(n, 1, out)``; member ``k`` is exactly the MLP with weights ``weights[i][k]``.
    """

    def __init__(
        self,
        in_dim: int,
        hidden_sizes: Sequence[int],
        generator: torch.Generator,
        n: int = 2,
    ) -> None:
        super().__init__()
        self.n = n
        sizes = [in_dim, *hidden_sizes, 1]
        for fan_in, fan_out in itertools.pairwise(sizes):
            self._add_layer(
                _uniform_(torch.empty(n, fan_in, fan_out), fan_in, generator),
                _uniform_(torch.empty(n, 1, fan_out), fan_in, generator),
            )

    def forward(
        self,
        obs_act: Tensor,
        compute_dtype: torch.dtype = torch.float32,
        detach_params: bool = False,
    ) -> Tensor:
        """Q values of every member, shape ``(n, B)``, fp32.

        ``detach_params=True`` evaluates with detached weights: gradients still flow to
        ``obs_act`` (the policy's action in the actor loss), but no weight gradient is
        computed, which saves the two largest matrix products of that backward pass.
        """
        layers = self._layers
        if detach_params:
            layers = [(w.detach(), b.detach()) for w, b in layers]
        *hidden, (w_out, b_out) = layers
        x = _cast(obs_act, compute_dtype).unsqueeze(0).expand(self.n, -1, -1)
        for w, b in hidden:
            x = torch.baddbmm(_cast(b, compute_dtype), x, _cast(w, compute_dtype)).relu_()
        q = torch.baddbmm(b_out, _cast(x, w_out.dtype), w_out)
        return q.squeeze(-1)
