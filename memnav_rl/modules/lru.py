"""The linear recurrent unit (LRU) of Orvieto et al. (2023) as a TorchRL recurrent module.

A diagonal complex linear recurrence over S state channels, one step per call or a
parallel (associative) scan over the T steps of a ``[B, T]`` window:

    h_t = λ ⊙ h_{t−1} + γ ⊙ (B x_t),          h_t ∈ ℂ^S, x_t ∈ ℝ^H
    y_t = Re(C h_t) + D ⊙ x_t,                 y_t ∈ ℝ^H

with the paper's stable exponential parametrisation λ_j = exp(−exp(ν_j) + i·exp(θ_j)), so
|λ_j| = exp(−exp(ν_j)) < 1 for every real ν_j (the modulus is also capped at the largest
number below 1 of its dtype, so it stays < 1 in floating point), and the normalisation
γ_j = exp(γ^log_j), initialised to √(1 − |λ_j|²) so that a white input gives a state of the
input's scale whatever the decay. ``"is_init"`` at step t forgets h_{t−1} (λ acts on a zero
state there), inside the scan as in a single step.

:class:`LinearRecurrentUnit` holds the parameters and the equations; :func:`linear_scan`
is the scan; :class:`LRUModule` is the tensordict module (state ``("lru", "h_real")``,
``("lru", "h_imag")``, each ``[*B, S]``: the complex state as two real tensors).
"""

from __future__ import annotations

import math

import torch
from tensordict.utils import NestedKey
from torch import nn

from memnav_rl.modules._recurrent_core import _RecurrentCore
from memnav_rl.modules.dnc import IS_INIT_KEY
from memnav_rl.modules.memory import _positive_int

LRU_STATE_KEYS: tuple[str, ...] = ("h_real", "h_imag")
"""Names of the state tensors under ``state_key``: Re h_t and Im h_t, each ``[*B, S]``."""


def linear_scan(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """All h_t of h_t = a_t ⊙ h_{t−1} + b_t (h_{−1} = 0) by a parallel prefix scan over dim 1.

    The pairs (a_t, b_t) compose associatively, (a, b) then (a', b') = (a'a, a'b + b'), so
    ⌈log₂ T⌉ rounds of Hillis–Steele doubling give every prefix: after the round of
    offset d each position holds the composition of the last 2d elements up to it.

    Args:
        a: ``[N, T, S]`` (real or complex) the per-step decay.
        b: ``[N, T, S]`` the per-step input (broadcastable against ``a``).

    Returns:
        h ``[N, T, S]``.

    >>> a = torch.full((1, 4, 1), 0.5)
    >>> b = torch.ones(1, 4, 1)
    >>> linear_scan(a, b).flatten().tolist()
    [1.0, 1.5, 1.75, 1.875]
    """
    a, b = torch.broadcast_tensors(a, b)
    steps = a.shape[1]
    offset = 1
    while offset < steps:
        b = torch.cat([b[:, :offset], a[:, offset:] * b[:, :-offset] + b[:, offset:]], 1)
        a = torch.cat([a[:, :offset], a[:, offset:] * a[:, :-offset]], 1)
        offset *= 2
    return b


def _below_one(dtype: torch.dtype) -> float:
    """The largest number below 1 in ``dtype``."""
    return 1.0 - torch.finfo(dtype).eps / 2


class LinearRecurrentUnit(nn.Module):
    """The LRU's parameters and equations (Orvieto et al. 2023, §3), no tensordict.

    Args:
        input_size: H, the width of x_t and of y_t (D acts elementwise).
        state_size: S, the number of complex state channels (default 128).
        r_min, r_max: |λ| is drawn uniformly on the ring r_min ≤ |λ| ≤ r_max of the complex
            plane (default 0.5, 0.999: decays from a few steps to about a thousand).
        max_phase: arg λ is drawn uniformly in [0, max_phase] (default 2π).

    Parameters: ``nu_log``, ``theta_log``, ``gamma_log`` ``[S]``; ``B_real``, ``B_imag``
    ``[S, H]``; ``C_real``, ``C_imag`` ``[H, S]``; ``D`` ``[H]``.

    >>> lru = LinearRecurrentUnit(3, state_size=4)
    >>> bool((lru.eigenvalues().abs() < 1).all())
    True
    """

    def __init__(
        self,
        input_size: int,
        state_size: int = 128,
        r_min: float = 0.5,
        r_max: float = 0.999,
        max_phase: float = 2 * math.pi,
    ) -> None:
        super().__init__()
        self.input_size = _positive_int("input_size", input_size)
        self.state_size = _positive_int("state_size", state_size)
        r_min, r_max, max_phase = float(r_min), float(r_max), float(max_phase)
        if not 0 <= r_min < r_max < 1:
            raise ValueError(
                f"r_min and r_max must satisfy 0 <= r_min < r_max < 1, got r_min={r_min}, "
                f"r_max={r_max}"
            )
        if not 0 < max_phase <= 2 * math.pi:
            raise ValueError(f"max_phase must lie in (0, 2π], got {max_phase}")
        self.r_min, self.r_max, self.max_phase = r_min, r_max, max_phase
        s, h = self.state_size, self.input_size
        u1, u2 = torch.rand(s), torch.rand(s)
        # |λ|² uniform in [r_min², r_max²]: uniform on the ring; ν = −log|λ|
        modulus = torch.sqrt(u1 * (r_max**2 - r_min**2) + r_min**2)
        self.nu_log = nn.Parameter(torch.log(-torch.log(modulus)))
        self.theta_log = nn.Parameter(torch.log(max_phase * u2.clamp_min(1e-4)))
        self.gamma_log = nn.Parameter(torch.log(torch.sqrt(1 - modulus**2)))
        self.B_real = nn.Parameter(torch.randn(s, h) / math.sqrt(2 * h))
        self.B_imag = nn.Parameter(torch.randn(s, h) / math.sqrt(2 * h))
        self.C_real = nn.Parameter(torch.randn(h, s) / math.sqrt(s))
        self.C_imag = nn.Parameter(torch.randn(h, s) / math.sqrt(s))
        self.D = nn.Parameter(torch.randn(h))

    def modulus(self) -> torch.Tensor:
        """|λ| = exp(−exp(ν)), ``[S]``, capped below 1 in its dtype."""
        return torch.exp(-torch.exp(self.nu_log)).clamp(max=_below_one(self.nu_log.dtype))

    def eigenvalues(self) -> torch.Tensor:
        """λ = |λ| e^{iθ}, θ = exp(θ^log): the complex diagonal of the recurrence, ``[S]``."""
        modulus, theta = self.modulus(), torch.exp(self.theta_log)
        return torch.complex(modulus * torch.cos(theta), modulus * torch.sin(theta))

    def gamma(self) -> torch.Tensor:
        """γ = exp(γ^log), the input normalisation, ``[S]`` (√(1 − |λ|²) at initialisation)."""
        return torch.exp(self.gamma_log)

    def input_term(self, x: torch.Tensor) -> torch.Tensor:
        """γ ⊙ (B x_t), complex ``[..., S]``, for x ``[..., H]``."""
        weight = torch.cat([self.B_real, self.B_imag], 0)
        both = nn.functional.linear(x, weight)
        gamma = self.gamma()
        return torch.complex(both[..., : self.state_size] * gamma, both[..., self.state_size :] * gamma)

    def output(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """y_t = Re(C h_t) + D ⊙ x_t, ``[..., H]``, for complex h ``[..., S]`` and x ``[..., H]``."""
        weight = torch.cat([self.C_real, -self.C_imag], 1)
        return nn.functional.linear(torch.cat([h.real, h.imag], -1), weight) + self.D * x

    def forward(
        self, x: torch.Tensor, h0: torch.Tensor, is_init: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the T steps of x ``[N, T, H]`` from h0 (complex ``[N, S]``), resets ``[N, T]``.

        Where ``is_init[:, t]`` is set, h_{t−1} is taken as 0. One step (T = 1) is the plain
        update; T > 1 uses :func:`linear_scan`. Returns (y ``[N, T, H]``, h ``[N, T, S]``).
        """
        lam = self.eigenvalues()
        keep = (~is_init).to(x.dtype).unsqueeze(-1)  # [N, T, 1]
        b = self.input_term(x)
        if x.shape[1] == 1:
            h = lam * (keep[:, 0] * h0) + b[:, 0]
            h = h.unsqueeze(1)
        else:
            a = lam * keep
            b = torch.cat([b[:, :1] + a[:, :1] * h0.unsqueeze(1), b[:, 1:]], 1)
            h = linear_scan(a, b)
        return self.output(h, x), h


class LRUModule(_RecurrentCore):
    """A :class:`LinearRecurrentUnit` reading x_t from the tensordict, state under ``"lru"``.

    Args:
        input_size: H, the width of x_t and of the output y_t.
        state_size: S (default 128); ``r_min``, ``r_max``, ``max_phase`` as in
            :class:`LinearRecurrentUnit`.

    Keyword Args:
        in_key: x_t ``[*B, H]`` (``[*B, T, H]`` in recurrent mode).
        out_key: y_t, same shape as x_t.
        state_key: prefix of the state (default ``"lru"``): ``(*state_key, "h_real")`` and
            ``(*state_key, "h_imag")``, each ``[*B, S]``; updates under ``("next", ...)``.
        is_init_key: episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        default_recurrent_mode: the mode outside ``set_recurrent_mode`` (default sequential).

    In recurrent mode the state of each row's first step is read and the T steps run as one
    parallel scan; the state after every step is written. A missing state reads as zeros;
    a state without ``is_init_key`` raises ``KeyError`` naming ``InitTracker``.
    Gradients flow through the state across the steps of a window (BPTT over T).

    >>> from tensordict import TensorDict
    >>> lru = LRUModule(6, state_size=5, in_key="x", out_key="y")
    >>> td = lru(TensorDict({"x": torch.randn(3, 6), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    >>> td["y"].shape, td["next", "lru", "h_imag"].shape
    (torch.Size([3, 6]), torch.Size([3, 5]))
    """

    def __init__(
        self,
        input_size: int,
        state_size: int = 128,
        r_min: float = 0.5,
        r_max: float = 0.999,
        max_phase: float = 2 * math.pi,
        *,
        in_key: NestedKey = "lru_input",
        out_key: NestedKey = "lru_output",
        state_key: NestedKey = "lru",
        is_init_key: NestedKey = IS_INIT_KEY,
        default_recurrent_mode: bool | None = None,
    ) -> None:
        unit = LinearRecurrentUnit(input_size, state_size, r_min, r_max, max_phase)
        super().__init__(
            unit.input_size,
            unit.input_size,
            LRU_STATE_KEYS,
            in_key=in_key,
            out_key=out_key,
            state_key=state_key,
            is_init_key=is_init_key,
            default_recurrent_mode=default_recurrent_mode,
        )
        self.lru = unit

    @property
    def state_size(self) -> int:
        """S, the number of complex state channels."""
        return self.lru.state_size

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of each state tensor: ``{"h_real": (S,), "h_imag": (S,)}``."""
        return {name: (self.lru.state_size,) for name in LRU_STATE_KEYS}

    def _scan(
        self, x: torch.Tensor, is_init: torch.Tensor, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        h0 = torch.complex(state["h_real"], state["h_imag"])
        y, h = self.lru(x, h0, is_init)
        return y, {"h_real": h.real, "h_imag": h.imag}

    def extra_repr(self) -> str:
        return f"input_size={self.input_size}, state_key={self.state_key!r}"
