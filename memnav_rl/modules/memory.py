"""The DNC's external memory and its access (Graves et al. 2016), with explicit state.

:class:`DNCMemory` has no learnable parameters: the controller emits the interface vector
ξ_t and the memory turns (ξ_t, state_{t−1}) into state_t. The state is a TensorDict,
never stored on the module, with the keys of :data:`STATE_KEYS` (shapes for batch B,
N slots, word size W, R read heads, one write head):

========================  ==============  ===========================================
key                       shape           symbol
========================  ==============  ===========================================
``"memory"``              ``[B, N, W]``   M_t
``"usage"``               ``[B, N]``      u_t
``"link"``                ``[B, N, N]``   L_t
``"precedence"``          ``[B, N]``      p_t
``"read_weights"``        ``[B, R, N]``   w^r_t
``"write_weights"``       ``[B, 1, N]``   w^w_t
``"read_vectors"``        ``[B, R, W]``   r_t
========================  ==============  ===========================================
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import nn

from memnav_rl.modules import _memory_kernel, addressing
from memnav_rl.modules.addressing import EPSILON

STATE_KEYS: tuple[str, ...] = (
    "memory",
    "usage",
    "link",
    "precedence",
    "read_weights",
    "write_weights",
    "read_vectors",
)
"""Names of the memory-state tensors, in the order of the table above."""


class DNCInterface(NamedTuple):
    """The interface vector ξ_t split into its parts, after their nonlinearities.

    Shapes for batch B, R read heads, word size W: ``read_keys`` k^r ``[B, R, W]``,
    ``read_strengths`` β^r ≥ 1 ``[B, R]``, ``write_key`` k^w ``[B, 1, W]``,
    ``write_strength`` β^w ≥ 1 ``[B, 1]``, ``erase`` e ∈ [0, 1] ``[B, W]``,
    ``write_vector`` v ``[B, W]``, ``free_gates`` f ∈ [0, 1] ``[B, R]``,
    ``allocation_gate`` g^a ∈ [0, 1] ``[B, 1]``, ``write_gate`` g^w ∈ [0, 1] ``[B, 1]``,
    ``read_modes`` π, a softmax over (backward, content, forward), ``[B, R, 3]``.
    """

    read_keys: torch.Tensor
    read_strengths: torch.Tensor
    write_key: torch.Tensor
    write_strength: torch.Tensor
    erase: torch.Tensor
    write_vector: torch.Tensor
    free_gates: torch.Tensor
    allocation_gate: torch.Tensor
    write_gate: torch.Tensor
    read_modes: torch.Tensor


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


class DNCMemory(nn.Module):
    """DNC memory access: interface split, addressing, write then read, for one time step.

    Args:
        memory_size: N, the number of slots (default 128).
        word_size: W, the slot width (default 32).
        num_reads: R, the number of read heads (default 2). One write head.
        epsilon: the constant of the cosine similarity's norms.

    The interface ξ_t has ``interface_size = R·W + 3W + 5R + 3`` entries, in this order:
    R read keys (R·W), R read strengths (R), write key (W), write strength (1), erase
    vector (W), write vector (W), R free gates (R), allocation gate (1), write gate (1),
    R × 3 read modes.

    Examples:
        >>> mem = DNCMemory(memory_size=8, word_size=4, num_reads=2)
        >>> mem.interface_size
        33
        >>> state = mem.initial_state(3)
        >>> new = mem(torch.randn(3, mem.interface_size), state)
        >>> new["read_vectors"].shape, new["link"].shape
        (torch.Size([3, 2, 4]), torch.Size([3, 8, 8]))
    """

    def __init__(
        self,
        memory_size: int = 128,
        word_size: int = 32,
        num_reads: int = 2,
        epsilon: float = EPSILON,
    ) -> None:
        super().__init__()
        self.memory_size = _positive_int("memory_size", memory_size)
        self.word_size = _positive_int("word_size", word_size)
        self.num_reads = _positive_int("num_reads", num_reads)
        if not epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {epsilon!r}")
        # The exact value stays a Python float (used in every step, so it is exact in any
        # dtype); the buffer, made from it in float64 and cast down, carries the module's
        # dtype and device, so that `.to(dtype/device)` moves the initial state with it.
        self._epsilon = float(epsilon)
        self.register_buffer("epsilon", self._epsilon_tensor(torch.get_default_dtype(), None))
        r, w = self.num_reads, self.word_size
        self._split = (r * w, r, w, 1, w, w, r, 1, 1, 3 * r)

    def _epsilon_tensor(self, dtype: torch.dtype, device: torch.device | None) -> torch.Tensor:
        return torch.tensor(self._epsilon, dtype=torch.float64, device=device).to(dtype)

    def _apply(self, fn, recurse=True):
        # A cast (float32 -> float64) must not carry the float32 rounding of epsilon along.
        super()._apply(fn, recurse)
        buf = self.epsilon
        if buf.is_floating_point():
            self.epsilon = self._epsilon_tensor(buf.dtype, buf.device)
        return self

    @property
    def interface_size(self) -> int:
        """Length of the interface vector ξ_t: R·W + 3W + 5R + 3."""
        return sum(self._split)

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of each state tensor (without the batch dims)."""
        n, w, r = self.memory_size, self.word_size, self.num_reads
        return {
            "memory": (n, w),
            "usage": (n,),
            "link": (n, n),
            "precedence": (n,),
            "read_weights": (r, n),
            "write_weights": (1, n),
            "read_vectors": (r, w),
        }

    def initial_state(
        self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None
    ) -> TensorDict:
        """All-zero state for ``batch_size`` samples (empty memory, nothing written or read).

        >>> DNCMemory(4, 2, 1).initial_state(2)["usage"]
        tensor([[0., 0., 0., 0.],
                [0., 0., 0., 0.]])
        """
        device = self.epsilon.device if device is None else device
        dtype = self.epsilon.dtype if dtype is None else dtype
        return TensorDict(
            {
                key: torch.zeros(batch_size, *shape, device=device, dtype=dtype)
                for key, shape in self.state_shapes().items()
            },
            batch_size=[batch_size],
            device=device,
        )

    def check_state(self, state: Mapping[str, torch.Tensor], batch: int) -> None:
        """Raise ``ValueError`` naming any state tensor that is missing or of the wrong shape."""
        for key, shape in self.state_shapes().items():
            if key not in state.keys():
                raise ValueError(f"DNC state is missing {key!r}; expected keys {STATE_KEYS}")
            got = tuple(state[key].shape)
            if got != (batch, *shape):
                raise ValueError(
                    f"DNC state {key!r} has shape {got}, expected {(batch, *shape)} "
                    f"(batch {batch}, memory_size={self.memory_size}, "
                    f"word_size={self.word_size}, num_reads={self.num_reads})"
                )

    def interface(self, xi: torch.Tensor) -> DNCInterface:
        """Split ξ_t ``[B, interface_size]`` into a :class:`DNCInterface` (with nonlinearities).

        >>> parts = DNCMemory(4, 2, 1).interface(torch.zeros(1, 16))
        >>> parts.read_modes, parts.write_gate
        (tensor([[[0.3333, 0.3333, 0.3333]]]), tensor([[0.5000]]))
        """
        if xi.shape[-1] != self.interface_size:
            raise ValueError(
                f"interface vector has {xi.shape[-1]} entries, expected interface_size="
                f"{self.interface_size} for word_size={self.word_size}, num_reads={self.num_reads}"
            )
        r, w = self.num_reads, self.word_size
        keys, beta_r, key_w, beta_w, erase, vec, free, g_a, g_w, modes = torch.split(
            xi, self._split, dim=-1
        )
        # The keys feed batched matrix products: make them contiguous (split gives views
        # with the interface's row stride, which send bmm's backward down a slow path).
        return DNCInterface(
            read_keys=keys.reshape(-1, r, w).contiguous(),
            read_strengths=addressing.oneplus(beta_r),
            write_key=key_w.unsqueeze(1).contiguous(),
            write_strength=addressing.oneplus(beta_w),
            erase=torch.sigmoid(erase),
            write_vector=vec,
            free_gates=torch.sigmoid(free),
            allocation_gate=torch.sigmoid(g_a),
            write_gate=torch.sigmoid(g_w),
            read_modes=F.softmax(modes.reshape(-1, r, 3), dim=-1),
        )

    def step(
        self,
        interface: DNCInterface,
        state: Mapping[str, torch.Tensor],
        link_grad: bool = True,
        out: Mapping[str, torch.Tensor] | None = None,
    ) -> dict:
        """One memory time step from an already split interface; returns the new state dict.

        ``link_grad=False`` computes L_t without autograd: valid when the state is
        detached before the next step, since the reads of this step use L_{t−1} (see
        :func:`~memnav_rl.modules.addressing.directional_weights`), so no gradient of
        this step's outputs flows through L_t. Then, if L_{t−1}, p_{t−1} and w^r_{t−1}
        are detached too, the link update and the forward/backward weightings run fused
        (:func:`~memnav_rl.modules.addressing.link_and_directional`), with the same values
        and the same gradient w.r.t. w^w_t.

        ``out`` maps state keys to destinations (e.g. time slices of preallocated
        ``[T, B, ...]`` buffers): each receives its state_t tensor, detached. Where the step
        can write there directly (the compiled step, the fused link) the returned tensor is
        the destination itself; otherwise the result is copied there.

        Order (Graves et al. 2016, Methods): usage u_t from w^w_{t−1}, w^r_{t−1} and the
        free gates; allocation a_t; write content c^w_t on M_{t−1}; write weighting w^w_t;
        erase-then-add M_t; link L_t and precedence p_t; forward/backward weightings from
        L_t and w^r_{t−1}; read content c^r_t on M_t; read weights w^r_t; read vectors r_t.

        >>> mem = DNCMemory(4, 2, 1)
        >>> new = mem.step(mem.interface(torch.zeros(1, 16)), mem.initial_state(1))
        >>> sorted(new)
        ['link', 'memory', 'precedence', 'read_vectors', 'read_weights', 'usage', 'write_weights']
        """
        eps = self._epsilon
        out = {} if out is None else out
        link_out = out.get("link")
        prev_memory = state["memory"]
        prev_link = state["link"]
        prev_precedence = state["precedence"]
        prev_read_weights = state["read_weights"]

        psi = addressing.retention(interface.free_gates, prev_read_weights)
        u = addressing.usage(state["usage"], state["write_weights"][:, 0], psi)
        alloc = addressing.allocation(u)
        write_content = addressing.content_weights(
            prev_memory, interface.write_key, interface.write_strength, eps
        )[:, 0]
        w = addressing.write_weighting(
            alloc, write_content, interface.allocation_gate, interface.write_gate
        )
        # Two forms of the same equations. Fused, where no gradient has to reach M_{t−1} or
        # L_{t−1} (the paper's truncated gradient): the write, the content read and the link
        # run as a few autograd functions whose backward passes are written out, since
        # autograd's own graph would build [B, N, W] and [B, N, N] gradients op by op. Plain
        # otherwise: every equation recorded by autograd, so the gradient crosses steps.
        fused = not link_grad and not (
            prev_memory.requires_grad
            or prev_link.requires_grad
            or prev_precedence.requires_grad
            or prev_read_weights.requires_grad
        )
        if fused:
            memory, read_content = addressing.write_and_read_content(
                prev_memory,
                w,
                interface.erase,
                interface.write_vector,
                interface.read_keys,
                interface.read_strengths,
                eps,
            )
        else:
            memory = addressing.erase_and_add(
                prev_memory, w, interface.erase, interface.write_vector
            )
            read_content = addressing.content_weights(
                memory, interface.read_keys, interface.read_strengths, eps
            )
        if not link_grad and not (
            prev_link.requires_grad
            or prev_precedence.requires_grad
            or prev_read_weights.requires_grad
        ):
            link, forward, backward = addressing.link_and_directional(
                prev_link, w, prev_precedence, prev_read_weights, out=link_out
            )
        else:
            with torch.set_grad_enabled(link_grad and torch.is_grad_enabled()):
                link = addressing.temporal_link(prev_link, w, prev_precedence)
            forward, backward = addressing.directional_weights(
                prev_link, w, prev_precedence, prev_read_weights
            )
        p = addressing.precedence(prev_precedence, w)
        read_weights = addressing.read_weighting(
            backward, read_content, forward, interface.read_modes
        )
        new = {
            "memory": memory,
            "usage": u,
            "link": link,
            "precedence": p,
            "read_weights": read_weights,
            "write_weights": w.unsqueeze(1),
            "read_vectors": (
                addressing.read_vectors_written(
                    memory, prev_memory, w, interface.erase, interface.write_vector, read_weights
                )
                if fused
                else addressing.read_vectors(memory, read_weights)
            ),
        }
        for key, dest in out.items():
            if dest is not new[key]:
                dest.copy_(new[key].detach())
        return new

    def truncated_step(
        self,
        xi: torch.Tensor,
        state: Mapping[str, torch.Tensor],
        out: Mapping[str, torch.Tensor] | None = None,
        reset: torch.Tensor | None = None,
    ) -> dict:
        """One step with the paper's truncated gradient: ξ_t ``[B, interface_size]`` → state_t.

        For a caller that detaches the state before the next step (no backpropagation
        through the memory across time steps): only ``"read_vectors"`` is returned
        differentiable (w.r.t. ξ_t), every other entry of state_t is detached. Values and
        the read vectors' gradient are those of ``step(interface(xi), state)``. On CPU
        float32/float64 with a detached state_{t−1} the step runs as one compiled pass
        forward and one backward (:mod:`memnav_rl.modules._memory_kernel`); elsewhere as
        :meth:`step` with ``link_grad=False``. ``out`` as in :meth:`step`.

        ``reset`` (optional, ``[B]`` bool): rows that start from the zero state, i.e. the
        step of ``state`` zeroed on those rows, without a zeroed copy of the state (the
        compiled step reads zeros there).

        >>> mem = DNCMemory(4, 2, 1)
        >>> xi = torch.zeros(1, 16, requires_grad=True)
        >>> new = mem.truncated_step(xi, mem.initial_state(1))
        >>> new["read_vectors"].requires_grad, new["memory"].requires_grad
        (True, False)
        """
        if xi.dim() != 2 or xi.shape[-1] != self.interface_size:
            raise ValueError(
                f"xi must be [B, interface_size={self.interface_size}] (word_size="
                f"{self.word_size}, num_reads={self.num_reads}), got shape {tuple(xi.shape)}"
            )
        # Checked on every call: the compiled loops index without bounds checks.
        self.check_state(state, xi.shape[0])
        if reset is not None and (reset.dtype != torch.bool or reset.shape != xi.shape[:1]):
            raise ValueError(
                f"reset must be a bool tensor of shape {tuple(xi.shape[:1])} (one flag per "
                f"row of xi), got dtype {reset.dtype} and shape {tuple(reset.shape)}"
            )
        # The numba kernel where it runs (CPU, float32/float64, a detached state): with the
        # memory detached the step needs no autograd graph at all, so one compiled pass
        # forward and one backward replace the tensor ops. Elsewhere the fused form of step.
        if _memory_kernel.supports(xi, state):
            return _memory_kernel.memory_step(xi, state, self._epsilon, out, reset)
        if reset is not None:
            state = {
                k: torch.where(reset.view(-1, *([1] * (v.dim() - 1))), 0.0, v)
                for k, v in state.items()
            }
        new = self.step(self.interface(xi), state, link_grad=False, out=out)
        return {k: (v if k == "read_vectors" else v.detach()) for k, v in new.items()}

    def forward(self, xi: torch.Tensor, state: TensorDictBase | Mapping) -> TensorDict:
        """Apply one step: ξ_t ``[B, interface_size]`` and state_{t−1} → state_t (TensorDict)."""
        if xi.dim() != 2:
            raise ValueError(f"xi must be [B, interface_size], got shape {tuple(xi.shape)}")
        batch = xi.shape[0]
        self.check_state(state, batch)
        new = self.step(self.interface(xi), state)
        return TensorDict(new, batch_size=[batch], device=xi.device)

    def extra_repr(self) -> str:
        return (
            f"memory_size={self.memory_size}, word_size={self.word_size}, "
            f"num_reads={self.num_reads}, interface_size={self.interface_size}"
        )
