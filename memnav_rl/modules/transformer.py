"""A causal transformer over the last K steps, as a TorchRL recurrent module (GTrXL gating optional).

The output at step t is a function of the inputs x_{t−K+1}, ..., x_t of the current episode
only. Each of the L layers is causal self-attention over a sliding band of w_l steps (the
query's own step and the m_l = w_l − 1 before it, Σ_l m_l = K − 1), so that the stack sees
exactly K steps (a band of w per layer gives a receptive field of Σ(w_l − 1) + 1). The
recurrent state is, per layer, the input stream of its last m_l steps (layer 0's are the
inputs x themselves), the keys and values being recomputed from it (a step of an
earlier episode stays there, masked, until it slides out):
``("transformer", "memory_<l>")`` ``[*B, m_l, D]``, oldest first, with
``("transformer", "valid")`` ``[*B, K − 1]`` (1 where a step of the past K − 1 belongs to
the current episode). ``"is_init"`` at step t masks out every step before t at every layer:
attention never looks at a step of an earlier episode. A step costs L attentions of one
query over w_l keys, as a collector runs it; a ``[B, T]`` window (recurrent mode) runs the
T queries of each layer at once, with the same numbers.

Each block is pre-LayerNorm multi-head attention, with a learned bias per head and per
distance (relative positions, as the band slides), then a position-wise MLP (width 2D),
each followed by a residual connection: identity + sublayer output or, with
``gated=True``, the GRU-type gate of GTrXL (Parisotto et al. 2020), whose bias b_g = 2
starts it near the identity. The output is the final LayerNorm of the top stream.
"""

from __future__ import annotations

import math

import torch
from tensordict.utils import NestedKey
from torch import nn

from memnav_rl.modules._recurrent_core import _RecurrentCore
from memnav_rl.modules.dnc import IS_INIT_KEY
from memnav_rl.modules.memory import _positive_int

VALID_KEY = "valid"
"""Name of the validity state ``[*B, K − 1]`` (a float 1/0, so the state packs in one dtype)."""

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


class BandAttention(nn.Module):
    """Multi-head attention of each query over a band of w keys, with a relative-position bias.

    ``forward(queries [N, Q, D], keys [N, S, D], allowed [N, Q, S], distance [Q, S])``:
    query q looks at key s where ``allowed[n, q, s]``; ``distance[q, s]`` (in 0..w−1 where
    allowed) picks the learned bias ``relative_bias [heads, w]`` added to the score. The
    queries and keys are already layer-normed. Returns ``[N, Q, D]``. Every query must be
    allowed at least one key (its own step always is).
    """

    def __init__(self, size: int, num_heads: int, span: int) -> None:
        super().__init__()
        self.size = _positive_int("size", size)
        self.num_heads = _positive_int("num_heads", num_heads)
        if size % num_heads:
            raise ValueError(f"num_heads must divide the width {size}, got num_heads={num_heads}")
        self.span = _positive_int("span", span)
        self.query = nn.Linear(size, size)
        self.key_value = nn.Linear(size, 2 * size)
        self.proj = nn.Linear(size, size)
        self.relative_bias = nn.Parameter(torch.zeros(num_heads, span))

    def forward(
        self, queries: torch.Tensor, keys: torch.Tensor, allowed: torch.Tensor, distance: torch.Tensor
    ) -> torch.Tensor:
        n, nq, d = queries.shape
        ns = keys.shape[1]
        heads, dh = self.num_heads, d // self.num_heads
        q = self.query(queries).view(n, nq, heads, dh).transpose(1, 2)  # [N, heads, Q, dh]
        k, v = self.key_value(keys).view(n, ns, 2, heads, dh).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2) / math.sqrt(dh)  # [N, heads, Q, S]
        scores = scores + self.relative_bias[:, distance.clamp(0, self.span - 1)]
        scores = scores.masked_fill(~allowed.unsqueeze(1), float("-inf"))
        out = torch.softmax(scores, -1) @ v  # [N, heads, Q, dh]
        return self.proj(out.transpose(1, 2).reshape(n, nq, d))


class TransformerBlock(nn.Module):
    """Pre-LN band attention then MLP, each with an identity or a GTrXL-gated residual.

    ``forward(stream [N, Q, D], context [N, S, D], allowed [N, Q, S], distance [Q, S])``:
    ``stream`` is the residual stream of the Q query steps, ``context`` the stream of the S
    steps they may attend to (their own included); returns the new stream ``[N, Q, D]``.
    With ``gated=True`` each sublayer's output goes through a ReLU and a :class:`GRUGate`
    with the stream (GTrXL); otherwise it is added.
    """

    def __init__(self, size: int, num_heads: int, span: int, gated: bool) -> None:
        super().__init__()
        self.norm_attention = nn.LayerNorm(size)
        self.attention = BandAttention(size, num_heads, span)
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

    def forward(
        self,
        stream: torch.Tensor,
        context: torch.Tensor,
        allowed: torch.Tensor,
        distance: torch.Tensor,
    ) -> torch.Tensor:
        attended = self.attention(
            self.norm_attention(stream), self.norm_attention(context), allowed, distance
        )
        h = self._residual("gate_attention", stream, attended)
        return self._residual("gate_mlp", h, self.mlp(self.norm_mlp(h)))


def layer_memories(context: int, num_layers: int) -> tuple[int, ...]:
    """m_l, the steps before the query that layer l attends to: Σ m_l = K − 1, near equal.

    The later layers get the remainder. Raises ``ValueError`` unless ``context`` > ``num_layers``
    (every layer must see at least one step back).

    >>> layer_memories(32, 2), layer_memories(4, 2), layer_memories(8, 3)
    ((15, 16), (1, 2), (2, 2, 3))
    """
    context = _positive_int("context", context)
    num_layers = _positive_int("num_layers", num_layers)
    if context <= num_layers:
        raise ValueError(
            f"context must exceed num_layers (each layer looks at least one step back), got "
            f"context={context}, num_layers={num_layers}"
        )
    base, extra = divmod(context - 1, num_layers)
    return tuple(base + (1 if layer >= num_layers - extra else 0) for layer in range(num_layers))


class WindowTransformerModule(_RecurrentCore):
    """Causal transformer whose output at t sees the last ``context`` (K) steps (module doc).

    Args:
        input_size: D, the width of x_t, of every layer's stream and of the output.
        context: K, the number of steps the output at t depends on, x_t included
            (default 32; must exceed ``num_layers``).
        num_layers: L, number of :class:`TransformerBlock` (default 2); layer l attends to
            its own step and the m_l before it (:func:`layer_memories`).
        num_heads: attention heads (default 4; must divide D).
        gated: GTrXL's GRU-type gating on the residuals (default ``True``).

    Keyword Args:
        in_key: x_t ``[*B, D]`` (``[*B, T, D]`` in recurrent mode).
        out_key: y_t ``[*B, D]``, the final LayerNorm of the top stream at step t.
        state_key: prefix of the state (default ``"transformer"``): ``(*state_key,
            "memory_<l>")`` ``[*B, m_l, D]`` for l = 0..L−1 (layer l's input stream of the
            m_l steps before, oldest first; an entry of an invalid step is never read)
            and ``(*state_key, "valid")`` ``[*B, K − 1]`` (the past K − 1 steps, oldest
            first); updates under ``("next", ...)``.
        is_init_key: episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        default_recurrent_mode: the mode outside ``set_recurrent_mode`` (default sequential).

    In recurrent mode the state stored at each row's first step is read. A missing state
    reads as an empty past; a state without ``is_init_key`` raises ``KeyError`` naming
    ``InitTracker``. Gradients reach the steps of the current call (the stored memories
    are data, like the LSTM's stored state).

    >>> from tensordict import TensorDict
    >>> tr = WindowTransformerModule(8, context=4, num_heads=2, in_key="x", out_key="y")
    >>> td = tr(TensorDict({"x": torch.randn(3, 8), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    >>> td["y"].shape, td["next", "transformer", "memory_1"].shape, td["next", "transformer", "valid"][0]
    (torch.Size([3, 8]), torch.Size([3, 2, 8]), tensor([0., 0., 1.]))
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
        memories = layer_memories(context, num_layers)
        if not isinstance(gated, bool):
            raise TypeError(f"gated must be a bool, got {gated!r}")
        super().__init__(
            input_size,
            input_size,
            (*(f"memory_{layer}" for layer in range(num_layers)), VALID_KEY),
            in_key=in_key,
            out_key=out_key,
            state_key=state_key,
            is_init_key=is_init_key,
            default_recurrent_mode=default_recurrent_mode,
        )
        self.context = context
        self.memories = memories
        self.blocks = nn.ModuleList(
            TransformerBlock(self.input_size, num_heads, m + 1, gated) for m in memories
        )
        self.norm_out = nn.LayerNorm(self.input_size)
        self.gated = gated

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """``{"memory_<l>": (m_l, D), ..., "valid": (K − 1,)}``."""
        shapes: dict[str, tuple[int, ...]] = {
            f"memory_{layer}": (m, self.input_size) for layer, m in enumerate(self.memories)
        }
        shapes[VALID_KEY] = (self.context - 1,)
        return shapes

    def past_validity(self, is_init: torch.Tensor, stored: torch.Tensor) -> torch.Tensor:
        """Validity of the K − 1 steps before the first one and of the T new ones, per step.

        Args:
            is_init: ``[N, T]`` bool.
            stored: ``[N, K − 1]`` bool, the stored validity of the steps before the first.

        Returns:
            ``[N, T, K − 1 + T]`` bool: entry (t, j) says whether step j of the sequence
            (the K − 1 stored ones, then the T new ones) belongs to step t's episode and is
            not after t.
        """
        n, steps = is_init.shape
        past = self.context - 1
        valid = torch.cat([stored, is_init.new_ones(n, steps)], 1)  # [N, M + T]
        t = torch.arange(steps, device=is_init.device)
        # index (in the sequence) of the last episode start at or before each step, or −1
        start = torch.where(is_init, t + past, torch.full_like(t, -1).expand(n, steps))
        start = start.cummax(1).values  # [N, T]
        j = torch.arange(past + steps, device=is_init.device)
        return valid[:, None, :] & (j >= start[..., None]) & (j <= (t + past)[:, None])

    def _scan(
        self, x: torch.Tensor, is_init: torch.Tensor, state: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        n, steps, _ = x.shape
        past = self.context - 1
        seq_valid = self.past_validity(is_init, state[VALID_KEY] > 0.5)  # [N, T, M + T]
        t = torch.arange(steps, device=x.device)
        new: dict[str, torch.Tensor] = {}
        stream = x
        for layer, (m, block) in enumerate(zip(self.memories, self.blocks)):
            memory = state[f"memory_{layer}"]  # [N, m, D]
            context = torch.cat([memory, stream], 1)  # [N, m + T, D]
            # query t (context index m + t) may look at context indices t .. m + t
            j = torch.arange(m + steps, device=x.device)
            distance = (t + m)[:, None] - j[None, :]  # [T, m + T]
            allowed = seq_valid[:, :, past - m :] & (distance >= 0) & (distance <= m)
            # step t's next memory: context indices t + 1 .. t + m (a strided view, no copy)
            new[f"memory_{layer}"] = context.unfold(1, m, 1)[:, 1:].transpose(-1, -2)
            stream = block(stream, context, allowed, distance)
        slots = t[:, None] + 1 + torch.arange(past, device=x.device)
        new[VALID_KEY] = seq_valid.gather(2, slots.expand(n, steps, past)).to(x.dtype)
        return self.norm_out(stream), new

    def extra_repr(self) -> str:
        return (
            f"input_size={self.input_size}, context={self.context}, memories={self.memories}, "
            f"gated={self.gated}, state_key={self.state_key!r}"
        )

