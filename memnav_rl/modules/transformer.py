"""A causal transformer over the last K steps, as a TorchRL recurrent module (GTrXL gating optional).

The output at step t is a function of the inputs x_{t−K+1}, ..., x_t of the current episode
only: the module keeps the last K inputs as its recurrent state (``("transformer",
"window")`` ``[*B, K, D]``, with ``("transformer", "valid")`` ``[*B, K]``, 1 where a slot
holds a step of the current episode), and at each step runs a stack of causal
self-attention blocks over that window with the new step appended and the oldest dropped.
``"is_init"`` at step t marks every slot before t invalid: attention never looks at a step
of an earlier episode, nor at one more than K − 1 steps back. Keeping inputs rather than
each layer's keys and values (as Transformer-XL does) is what bounds the receptive field
at K steps with more than one layer: with cached keys and values, layer l would see
l·K steps back.

Each block is pre-LayerNorm multi-head attention then a position-wise MLP (width 2D),
each followed by a residual connection: identity + sublayer output, or, with
``gated=True``, the GRU-type gate of GTrXL (Parisotto et al. 2020), whose bias b_g = 2
starts it near the identity. Positions carry a learned embedding per slot age. The
output is the final LayerNorm of the last slot (the current step).

In recurrent mode (``[B, T]`` windows, for training) every step's window is formed from
the stored window of the first step and the T new inputs, and all B·T windows run as one
batch: the outputs equal those of T sequential calls.
"""

from __future__ import annotations

import math

import torch
from tensordict.utils import NestedKey
from torch import nn

from memnav_rl.modules._recurrent_core import _RecurrentCore
from memnav_rl.modules.dnc import IS_INIT_KEY
from memnav_rl.modules.memory import _positive_int

TRANSFORMER_STATE_KEYS: tuple[str, ...] = ("window", "valid")
"""Names of the state tensors under ``state_key``: the last K inputs ``[*B, K, D]`` and
their validity ``[*B, K]`` (1.0 for a step of the current episode, else 0.0; a float so
that the whole state packs in one dtype)."""

GATE_BIAS = 2.0
"""GTrXL's initial gate bias b_g: the update gate starts at σ(−2) ≈ 0.12, near the identity."""


class GRUGate(nn.Module):
    """GTrXL's GRU-type gating g(x, y) of the residual stream x and a sublayer output y.

    r = σ(W_r y + U_r x), z = σ(W_z y + U_z x − b_g), ĥ = tanh(W_g y + U_g (r ⊙ x)),
    g = (1 − z) ⊙ x + z ⊙ ĥ; all ``[..., D]``.

    >>> gate = GRUGate(4)
    >>> gate(torch.zeros(2, 4), torch.zeros(2, 4)).shape
    torch.Size([2, 4])
    """

    def __init__(self, size: int, gate_bias: float = GATE_BIAS) -> None:
        super().__init__()
        self.size = _positive_int("size", size)
        self.from_y = nn.Linear(size, 3 * size, bias=False)  # W_r, W_z, W_g
        self.from_x = nn.Linear(size, 2 * size)  # U_r, U_z (and their biases)
        self.candidate_x = nn.Linear(size, size, bias=False)  # U_g
        self.gate_bias = float(gate_bias)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        wr, wz, wg = self.from_y(y).chunk(3, -1)
        ur, uz = self.from_x(x).chunk(2, -1)
        r = torch.sigmoid(wr + ur)
        z = torch.sigmoid(wz + uz - self.gate_bias)
        candidate = torch.tanh(wg + self.candidate_x(r * x))
        return torch.lerp(x, candidate, z)


class CausalAttention(nn.Module):
    """Multi-head scaled dot-product self-attention under a boolean ``allowed`` mask.

    ``forward(h [N, K, D], allowed [N, Q, K], queries)`` attends from the last Q positions
    (``queries=Q``) to all K; ``allowed[n, q, k]`` says whether query q may look at key k.
    Returns ``[N, Q, D]``. Every query must be allowed at least one key.
    """

    def __init__(self, size: int, num_heads: int) -> None:
        super().__init__()
        self.size = _positive_int("size", size)
        self.num_heads = _positive_int("num_heads", num_heads)
        if size % num_heads:
            raise ValueError(f"num_heads must divide the width {size}, got num_heads={num_heads}")
        self.qkv = nn.Linear(size, 3 * size)
        self.proj = nn.Linear(size, size)

    def forward(self, h: torch.Tensor, allowed: torch.Tensor, queries: int) -> torch.Tensor:
        n, k, d = h.shape
        heads, dh = self.num_heads, d // self.num_heads
        w_q, w_kv = self.qkv.weight.split([d, 2 * d])
        b_q, b_kv = self.qkv.bias.split([d, 2 * d])
        q = nn.functional.linear(h[:, k - queries :], w_q, b_q)
        key, value = nn.functional.linear(h, w_kv, b_kv).chunk(2, -1)
        q = q.view(n, queries, heads, dh).transpose(1, 2)  # [N, heads, Q, dh]
        key = key.view(n, k, heads, dh).transpose(1, 2)
        value = value.view(n, k, heads, dh).transpose(1, 2)
        scores = q @ key.transpose(-1, -2) / math.sqrt(dh)  # [N, heads, Q, K]
        scores = scores.masked_fill(~allowed.unsqueeze(1), float("-inf"))
        out = torch.softmax(scores, -1) @ value  # [N, heads, Q, dh]
        return self.proj(out.transpose(1, 2).reshape(n, queries, d))


class TransformerBlock(nn.Module):
    """Pre-LN attention then MLP, each with an identity or GTrXL-gated residual, ``[N, K, D]``.

    ``forward(h, allowed, queries)`` returns the new residual stream of the last
    ``queries`` positions, ``[N, queries, D]``. With ``gated=True`` each sublayer's output
    goes through a ReLU and a :class:`GRUGate` with the stream (GTrXL); otherwise it is added.
    """

    def __init__(self, size: int, num_heads: int, gated: bool) -> None:
        super().__init__()
        self.norm_attention = nn.LayerNorm(size)
        self.attention = CausalAttention(size, num_heads)
        self.norm_mlp = nn.LayerNorm(size)
        self.mlp = nn.Sequential(nn.Linear(size, 2 * size), nn.ReLU(), nn.Linear(2 * size, size))
        self.gated = bool(gated)
        if self.gated:
            self.gate_attention = GRUGate(size)
            self.gate_mlp = GRUGate(size)

    def _residual(self, gate: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if self.gated:
            return getattr(self, gate)(x, torch.relu(y))
        return x + y

    def forward(self, h: torch.Tensor, allowed: torch.Tensor, queries: int) -> torch.Tensor:
        attended = self.attention(self.norm_attention(h), allowed, queries)
        h = self._residual("gate_attention", h[:, h.shape[1] - queries :], attended)
        return self._residual("gate_mlp", h, self.mlp(self.norm_mlp(h)))


class WindowTransformerModule(_RecurrentCore):
    """Causal transformer over the last ``context`` (K) steps; the window is the state.

    Args:
        input_size: D, the width of x_t, of the tokens and of the output.
        context: K, the number of steps the output at t may depend on, x_t included
            (default 32).
        num_layers: number of :class:`TransformerBlock` (default 2).
        num_heads: attention heads (default 4; must divide D).
        gated: GTrXL's GRU-type gating on the residuals (default ``True``).

    Keyword Args:
        in_key: x_t ``[*B, D]`` (``[*B, T, D]`` in recurrent mode).
        out_key: y_t ``[*B, D]``, the final LayerNorm of the current step's stream.
        state_key: prefix of the state (default ``"transformer"``): ``(*state_key,
            "window")`` ``[*B, K, D]`` (the last K inputs, oldest first, 0 in invalid
            slots) and ``(*state_key, "valid")`` ``[*B, K]``; updates under ``("next", ...)``.
        is_init_key: episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        default_recurrent_mode: the mode outside ``set_recurrent_mode`` (default sequential).

    A missing state reads as an empty window; a state without ``is_init_key`` raises
    ``KeyError`` naming ``InitTracker``. Gradients reach the inputs of the current window
    that lie in the current call (the stored window is data, like the LSTM's stored state).

    >>> from tensordict import TensorDict
    >>> tr = WindowTransformerModule(8, context=4, num_heads=2, in_key="x", out_key="y")
    >>> td = tr(TensorDict({"x": torch.randn(3, 8), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    >>> td["y"].shape, td["next", "transformer", "window"].shape, td["next", "transformer", "valid"][0]
    (torch.Size([3, 8]), torch.Size([3, 4, 8]), tensor([0., 0., 0., 1.]))
    """

    def __init__(
        self,
        input_size: int,
        context: int = 32,
        num_layers: int = 2,
        num_heads: int = 4,
        gated: bool = True,
        *,
        in_key: NestedKey = "transformer_input",
        out_key: NestedKey = "transformer_output",
        state_key: NestedKey = "transformer",
        is_init_key: NestedKey = IS_INIT_KEY,
        default_recurrent_mode: bool | None = None,
    ) -> None:
        super().__init__(
            input_size,
            input_size,
            TRANSFORMER_STATE_KEYS,
            in_key=in_key,
            out_key=out_key,
            state_key=state_key,
            is_init_key=is_init_key,
            default_recurrent_mode=default_recurrent_mode,
        )
        self.context = _positive_int("context", context)
        num_layers = _positive_int("num_layers", num_layers)
        if not isinstance(gated, bool):
            raise TypeError(f"gated must be a bool, got {gated!r}")
        # slot k of a window holds the step K − 1 − k steps back
        self.position_embedding = nn.Parameter(0.02 * torch.randn(self.context, input_size))
        self.blocks = nn.ModuleList(
            TransformerBlock(input_size, num_heads, gated) for _ in range(num_layers)
        )
        self.norm_out = nn.LayerNorm(input_size)
        self.gated = gated

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """``{"window": (K, D), "valid": (K,)}``."""
        return {"window": (self.context, self.input_size), "valid": (self.context,)}

    def windows(
        self, x: torch.Tensor, is_init: torch.Tensor, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The window of every step: inputs ``[N, T, K, D]`` (0 where invalid) and validity ``[N, T, K]`` bool.

        Step t's window holds x_{t−K+1}, ..., x_t, drawn from the stored window (the K
        steps before the first one) and x ``[N, T, D]``; a slot is valid if it was valid in
        the store (or is a new step) and lies at or after the last ``is_init`` up to t.
        """
        n, steps, _ = x.shape
        k = self.context
        seq = torch.cat([state["window"], x], 1)  # [N, K + T, D]
        stored = state["valid"] > 0.5
        valid = torch.cat([stored, torch.ones(n, steps, dtype=torch.bool, device=x.device)], 1)
        t = torch.arange(steps, device=x.device)
        # absolute index (in seq) of the last episode start at or before each step, or −1
        start = torch.where(is_init, t + k, torch.full_like(t, -1).expand(n, steps))
        start = start.cummax(1).values  # [N, T]
        pos = t[:, None] + 1 + torch.arange(k, device=x.device)  # [T, K], slot k of step t
        win_valid = valid[:, pos] & (pos >= start[..., None])  # [N, T, K]
        win = seq[:, pos] * win_valid[..., None].to(x.dtype)  # [N, T, K, D]
        return win, win_valid

    def attend(self, win: torch.Tensor, win_valid: torch.Tensor) -> torch.Tensor:
        """The transformer on windows ``[M, K, D]`` with validity ``[M, K]``: y ``[M, D]``.

        Query i may look at key j ≤ i when j is valid, and always at itself (an invalid
        query's output is never looked at by a valid one, so it only has to be finite).
        """
        k = win.shape[1]
        idx = torch.arange(k, device=win.device)
        causal = idx[None, :] <= idx[:, None]  # [K, K]
        allowed = causal & (win_valid[:, None, :] | torch.eye(k, dtype=torch.bool, device=win.device))
        h = win + self.position_embedding
        for i, block in enumerate(self.blocks):
            last = i == len(self.blocks) - 1
            queries = 1 if last else k
            h = block(h, allowed[:, k - queries :], queries)
        return self.norm_out(h[:, -1])

    def _scan(
        self, x: torch.Tensor, is_init: torch.Tensor, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        n, steps, d = x.shape
        win, win_valid = self.windows(x, is_init, state)
        y = self.attend(win.reshape(n * steps, self.context, d), win_valid.reshape(n * steps, -1))
        return y.reshape(n, steps, d), {"window": win, "valid": win_valid.to(x.dtype)}

    def extra_repr(self) -> str:
        return (
            f"input_size={self.input_size}, context={self.context}, "
            f"num_layers={len(self.blocks)}, gated={self.gated}, state_key={self.state_key!r}"
        )
