"""The DNC core as a TorchRL recurrent module: an LSTM controller driving :class:`DNCMemory`.

:class:`DNCModule` follows the conventions of ``torchrl.modules.LSTMModule``: it reads its
state from ``(state_key, name)`` (``state_key="dnc"`` by default) and writes the updated
state to ``("next", state_key, name)``, resets the state to zeros where ``"is_init"`` is
set (a state without ``"is_init"`` raises ``KeyError``), gives a
:meth:`~DNCModule.make_tensordict_primer`, and runs either one step per call (sequential
mode, for collection) or over the time dim of ``[B, T]`` data under
``torchrl.modules.set_recurrent_mode(True)`` (for training). The key set-up, the reading
and writing of the state, the primer and the mode are those of every memory core
(:mod:`memnav_rl.modules._recurrent_core`); this module adds the DNC's step and the
training path over a whole window.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.transforms import TensorDictPrimer

from memnav_rl.modules import _memory_kernel

# The key helpers and the missing-flag error lived here before every core shared them;
# they stay importable from this module.
from memnav_rl.modules._recurrent_core import (  # noqa: F401
    IS_INIT_KEY,
    _check_key,
    _key_tuple,
    _RecurrentCore,
    forward_with_is_init,
    missing_is_init_error,
)
from memnav_rl.modules.memory import STATE_KEYS, DNCMemory, _positive_int

__all__ = [
    "CONTROLLER_KEYS",
    "IS_INIT_KEY",
    "MEMORY_STATE_KEYS",
    "DNCModule",
    "forward_with_is_init",
    "missing_is_init_error",
]

CONTROLLER_KEYS: tuple[str, ...] = ("controller_h", "controller_c")
"""Names of the controller LSTM's state tensors under ``state_key`` (each ``[B, hidden]``)."""

MEMORY_STATE_KEYS: tuple[str, ...] = STATE_KEYS
"""Names of the memory-state tensors under ``state_key``: the ones detached across time steps."""

_BROADCAST_ZERO = frozenset({"link", "memory"})
_KERNEL_RESET = frozenset(STATE_KEYS) - {"read_vectors"}
"""State entries the compiled memory step reads as zero on its reset rows itself."""


class _ZeroStatePrimer(TensorDictPrimer):
    """``TensorDictPrimer`` of a zero state whose partial resets write no full-size zeros.

    At a partial reset the stock primer builds a full zero tensor per entry and merges it
    with the previous state (``torch.where``); the env then merges the reset data into
    the carried state again (``torch.where`` over the reset rows). Here the reset data is
    one zero broadcast over the batch (no memory), so only the env's merge touches the
    state: the same values, one pass over the N × N link instead of three. A full reset
    (or the first) writes ordinary zero tensors, as the stock primer does.
    """

    def _reset_func(self, tensordict, tensordict_reset):
        parent = self.parent
        if (
            parent is not None
            and parent.batch_locked
            and self.primers.shape[: len(parent.shape)] != parent.batch_size
        ):
            self.primers = self._expand_shape(self.primers)
        reset = None
        if tensordict is not None:
            try:
                reset = tensordict.get(self.reset_key, None)
            except RuntimeError:  # no parent or several reset keys: reset everything
                reset = None
        if reset is not None and not bool(reset.any()):
            return tensordict_reset
        partial = reset is not None and not bool(reset.all())
        for key, spec in self.primers.items(True, True):
            if partial:
                zero = torch.zeros((), dtype=spec.dtype, device=spec.device)
                value = zero.expand(spec.shape)
            else:
                value = torch.zeros(spec.shape, dtype=spec.dtype, device=spec.device)
            tensordict_reset.set(key, value)
        return tensordict_reset


def _lstm_gates(gates: torch.Tensor, c_prev: torch.Tensor):
    """``torch.nn.LSTMCell``'s gates (i, f, g, o) from their pre-activations ``[B, 4H]``:
    (i, f, g, o, c_t, tanh c_t, h_t)."""
    in_gate, forget_gate, cell_gate, out_gate = gates.chunk(4, dim=-1)
    i, f, o = torch.sigmoid(in_gate), torch.sigmoid(forget_gate), torch.sigmoid(out_gate)
    g = torch.tanh(cell_gate)
    c = torch.addcmul(f * c_prev, i, g)
    tanh_c = torch.tanh(c)
    return i, f, g, o, c, tanh_c, o * tanh_c


def _input_part(x: torch.Tensor, weight_ih: torch.Tensor, bias_ih, bias_hh) -> torch.Tensor:
    """The LSTM gates' part that does not depend on the recurrence: ``x [..., D]`` →
    ``W_ih[:, :D] x + b_ih + b_hh`` ``[..., 4H]`` (one product for every step at once)."""
    bias = None if bias_ih is None else bias_ih + bias_hh
    return nn.functional.linear(x, weight_ih[:, : x.shape[-1]], bias)


class _ControllerWindow(torch.autograd.Function):
    """The DNC over a ``[B, T]`` window in one autograd node (detached memory, compiled step).

    With the memory state detached between steps (the paper's truncated gradient), the
    read vectors r_{t−1} that enter the controller at step t are constants, and the
    gradient of the window is: the compiled memory step's backward at each step (∂r_t →
    ∂ξ_t, independent across steps), the interface layer, and the controller LSTM's
    backpropagation through time (through h and c only). The forward runs without autograd
    and the backward is written out here, with the weights' gradients as one product over
    the window each (instead of ~15 autograd nodes per step).

    Inputs: the controller's input ``x [B, T, input_size]``, the LSTM cell's ``weight_ih
    [4H, input_size + R·W]`` (on [x_t, r_{t−1}]), ``weight_hh [4H, H]``, ``bias_ih``,
    ``bias_hh [4H]`` (or None), the interface layer's weight ``[I, H]`` and bias ``[I]``, the
    window-start ``h_0, c_0 [B, H]``, then (no gradient) the episode-start flags ``init [B,
    T]``, the window-start memory state (a dict), the ``[T, B, ...]`` destination buffers of
    the memory state, ε. Outputs ``H, C [B, T, H]`` and ``R [B, T, R, W]``; the memory state
    is written into the buffers. The input part of the gates is one product over the window,
    and ``weight_ih`` gets its gradient as one product on [x_t, r_{t−1}].
    """

    @staticmethod
    def forward(ctx, x, weight_ih, weight_hh, bias_ih, bias_hh, w_int, b_int, h0, c0, init, state,
                buffers, eps):  # fmt: skip
        steps, width = x.shape[1], x.shape[2]
        x_proj = _input_part(x, weight_ih, bias_ih, bias_hh)
        weight_reads = weight_ih[:, width:]
        h, c, reads = h0, c0, state["read_vectors"]
        # r_t of every step in one [T, B, R, W] buffer; the episode starts as a [T, B] array
        all_reads = reads.new_empty(steps, *reads.shape)
        starts = init.t().contiguous()
        memory = _memory_kernel.WindowSteps(state, buffers, all_reads, starts.numpy(), eps)
        any_start = starts.any(1).tolist()
        weight_reads_t, weight_hh_t = weight_reads.t(), weight_hh.t()
        hs, cs, saved = [], [], []
        for t, x_t in enumerate(x_proj.unbind(1)):
            flags = starts[t] if any_start[t] else None
            if flags is not None:
                keep = flags.view(-1, 1)
                h = torch.where(keep, 0.0, h)
                c = torch.where(keep, 0.0, c)
                reads = torch.where(flags.view(-1, 1, 1), 0.0, reads)
            gates = torch.addmm(x_t, reads.flatten(1), weight_reads_t)
            gates = torch.addmm(gates, h, weight_hh_t)
            i, f, g, o, c_new, tanh_c, h_new = _lstm_gates(gates, c)
            memory.forward(t, nn.functional.linear(h_new, w_int, b_int))
            saved.append((i, f, g, o, c, tanh_c, h, reads, flags))
            h, c, reads = h_new, c_new, all_reads[t]
            hs.append(h)
            cs.append(c)
        # Kept as attributes, not save_for_backward: the state slices alias buffers whose
        # other slices are written meanwhile; the saved tensors are never written again.
        H = torch.stack(hs, 1)
        ctx.saved = saved
        ctx.memory = memory
        # H: an output, never written (the interface layer's input); x: the input, which the
        # module never writes either
        ctx.save_for_backward(H, x)
        ctx.weights = (weight_ih, weight_hh, w_int, bias_ih is not None, b_int is not None)
        ctx.coefficients = _ControllerWindow._coefficients(saved)
        ctx.set_materialize_grads(False)
        return H, torch.stack(cs, 1), all_reads.transpose(0, 1)

    @staticmethod
    def _coefficients(saved: list) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The LSTM backward's local derivatives for all steps at once, ``[T, B, ...]``:
        (∂gates/∂(dc, dc, dc, dh) ``[T, B, 4H]``, ∂c_t/∂h_t's factor o (1 − tanh² c_t)
        ``[T, B, H]``, the forget gate f ``[T, B, H]``)."""
        i, f, g, o, c_prev, tanh_c = (torch.stack([s[k] for s in saved]) for k in range(6))
        gates = torch.cat(
            [g * i * (1 - i), c_prev * f * (1 - f), i * (1 - g * g), tanh_c * o * (1 - o)],
            dim=-1,
        )
        return gates, o * (1 - tanh_c * tanh_c), f

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_h, grad_c, grad_r):
        weight_ih, weight_hh, w_int, has_bias, has_int_bias = ctx.weights
        saved, (H, x) = ctx.saved, ctx.saved_tensors
        coef_gates, coef_c, forget = ctx.coefficients
        batch, steps = H.shape[:2]
        # ∂r_t → ∂ξ_t at each step (the memory state is a constant to every step)
        if grad_r is None:
            grad_xi = H.new_zeros(batch, steps, w_int.shape[0])
        else:
            grad_xi = ctx.memory.backward(grad_r.transpose(0, 1)).transpose(0, 1)
        grad_xi_h = torch.matmul(grad_xi, w_int)
        grad_h = grad_xi_h if grad_h is None else grad_h + grad_xi_h
        grad_gates = [None] * steps
        dh_next = dc_next = None
        for t in range(steps - 1, -1, -1):
            flags = saved[t][8]
            dh = grad_h[:, t] if dh_next is None else grad_h[:, t] + dh_next
            # through h_t = o tanh c_t and c_t = f c_{t−1} + i g, then the gates' activations
            dc = dh * coef_c[t]
            if grad_c is not None:
                dc = dc + grad_c[:, t]
            if dc_next is not None:
                dc = dc + dc_next
            grad_gates[t] = torch.cat([dc, dc, dc, dh], dim=-1).mul_(coef_gates[t])
            dh_next = grad_gates[t] @ weight_hh
            dc_next = dc * forget[t]
            if flags is not None:  # h_{t−1}, c_{t−1} were replaced by zeros on those rows
                keep = flags.view(-1, 1)
                dh_next = torch.where(keep, 0.0, dh_next)
                dc_next = torch.where(keep, 0.0, dc_next)
        grad_gates = torch.stack(grad_gates, 1)
        flat_gates = grad_gates.reshape(batch * steps, -1)
        width = x.shape[2]
        h_prev = torch.stack([s[6] for s in saved], 1).reshape(batch * steps, -1)
        r_prev = torch.stack([s[7].flatten(1) for s in saved], 1).reshape(batch * steps, -1)
        inputs = torch.cat([x.reshape(batch * steps, width), r_prev], 1)  # [x_t, r_{t−1}]
        grad_weight_ih = flat_gates.t() @ inputs
        grad_weight_hh = flat_gates.t() @ h_prev
        grad_x = (flat_gates @ weight_ih[:, :width]).view(batch, steps, width)
        grad_bias_ih = flat_gates.sum(0) if has_bias else None
        grad_bias_hh = None if grad_bias_ih is None else grad_bias_ih.clone()
        flat_xi = grad_xi.reshape(batch * steps, -1)
        grad_w_int = flat_xi.t() @ H.reshape(batch * steps, -1)
        grad_b_int = flat_xi.sum(0) if has_int_bias else None
        return (grad_x, grad_weight_ih, grad_weight_hh, grad_bias_ih, grad_bias_hh, grad_w_int,
                grad_b_int, dh_next, dc_next, None, None, None, None)  # fmt: skip


class DNCModule(_RecurrentCore):
    """LSTM controller + DNC memory, one or T time steps per call, state in the tensordict.

    At step t the controller reads ``[x_t, r_{t−1}]`` (the input and the previous step's R
    read vectors), emits h_t; a linear layer maps h_t to the interface vector ξ_t; the
    memory steps to state_t; the module writes ``[h_t, r_t]`` to ``out_key``.

    Args:
        input_size: width of x_t (the ``in_key`` entry's last dim).
        hidden_size: controller LSTM width (default 128).
        memory_size: N (default 128).
        word_size: W (default 32).
        num_reads: R (default 2); one write head.

    Keyword Args:
        in_key: key of x_t, ``[*B, input_size]`` (``[*B, T, input_size]`` in recurrent mode).
        out_key: key written with ``[h_t, r_t]``, ``[*B, hidden_size + R·W]``.
        state_key: prefix of the state entries (default ``"dnc"``): the state is read from
            ``(*state_key, name)`` and written to ``("next", *state_key, name)``. Two DNCs in
            one model need different prefixes (see
            :func:`~memnav_rl.modules.recurrent_state_keys`, which detects a clash).
        is_init_key: key of the episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        detach_memory: if ``True`` (default, as in the paper: no backpropagation through
            the external memory across time steps), the memory-state tensors carried
            into a step (:data:`MEMORY_STATE_KEYS`: memory, usage, link, precedence,
            read_weights, write_weights and read_vectors) are detached; the controller's
            h and c are not, so the LSTM is trained by BPTT over the window.
        default_recurrent_mode: the mode used outside a ``set_recurrent_mode`` context
            (default sequential).

    State keys (read from ``(state_key, k)``, written to ``("next", state_key, k)``):
    ``memory [*B, N, W]``, ``usage [*B, N]``, ``link [*B, N, N]``, ``precedence [*B, N]``,
    ``read_weights [*B, R, N]``, ``write_weights [*B, 1, N]``, ``read_vectors [*B, R, W]``,
    ``controller_h``, ``controller_c`` ``[*B, hidden_size]``. A missing state reads as
    zeros; a state of the wrong shape raises ``ValueError``. A state without
    ``is_init_key`` raises ``KeyError`` naming the fix (``InitTracker``): without the flag
    the module could not tell an episode start from a continuation. A call with neither
    (a one-off call) starts every row from the zero state.

    Examples:
        >>> from tensordict import TensorDict
        >>> dnc = DNCModule(6, hidden_size=8, memory_size=5, word_size=4, num_reads=2,
        ...                 in_key="x", out_key="y")
        >>> td = TensorDict({"x": torch.randn(3, 6), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
        >>> out = dnc(td)
        >>> out["y"].shape, out["next", "dnc", "link"].shape
        (torch.Size([3, 16]), torch.Size([3, 5, 5]))
        >>> sorted(dnc.make_tensordict_primer().primers["dnc"].keys())[:3]
        ['controller_c', 'controller_h', 'link']
    """

    _display_name = "DNCModule"
    _primer_class = _ZeroStatePrimer

    def __init__(
        self,
        input_size: int,
        hidden_size: int = 128,
        memory_size: int = 128,
        word_size: int = 32,
        num_reads: int = 2,
        *,
        in_key: NestedKey = "dnc_input",
        out_key: NestedKey = "dnc_output",
        state_key: NestedKey = "dnc",
        is_init_key: NestedKey = IS_INIT_KEY,
        detach_memory: bool = True,
        default_recurrent_mode: bool | None = None,
    ) -> None:
        input_size = _positive_int("input_size", input_size)
        hidden_size = _positive_int("hidden_size", hidden_size)
        memory = DNCMemory(memory_size, word_size, num_reads)  # checks N, W, R; no parameters
        super().__init__(
            input_size,
            hidden_size + memory.num_reads * memory.word_size,  # [h_t, r_t]
            MEMORY_STATE_KEYS + CONTROLLER_KEYS,
            in_key=in_key,
            out_key=out_key,
            state_key=state_key,
            is_init_key=is_init_key,
            default_recurrent_mode=default_recurrent_mode,
        )
        self.hidden_size = hidden_size
        self.memory = memory
        read_width = self.memory.num_reads * self.memory.word_size
        self.controller = nn.LSTMCell(self.input_size + read_width, self.hidden_size)
        self.interface_layer = nn.Linear(self.hidden_size, self.memory.interface_size)
        self.detach_memory = bool(detach_memory)
        self._shapes = self.state_shapes()  # fixed by the sizes above

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of every state tensor under ``"dnc"``."""
        shapes = self.memory.state_shapes()
        shapes.update({k: (self.hidden_size,) for k in CONTROLLER_KEYS})
        return shapes

    def _like(self) -> torch.Tensor:
        return self.interface_layer.weight

    def _carry(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The state passed to the next step: memory parts detached if ``detach_memory``."""
        if not self.detach_memory or not torch.is_grad_enabled():
            return state  # (without autograd there is no graph to cut)
        return {k: (v.detach() if k in MEMORY_STATE_KEYS else v) for k, v in state.items()}

    def _recurrent_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(W_ih[:, input_size:]ᵀ, W_hhᵀ)``, ``[R·W, 4H]`` and ``[H, 4H]``: the gates'
        weights on r_{t−1} and on h_{t−1} (views, no copy)."""
        cell = self.controller
        return cell.weight_ih[:, self.input_size :].t(), cell.weight_hh.t()

    def _step(
        self,
        x_proj: torch.Tensor,
        recurrent_weights: tuple[torch.Tensor, torch.Tensor],
        state: dict[str, torch.Tensor],
        out: dict[str, torch.Tensor] | None = None,
        reset: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One time step from the projected input ``x_proj [B, 4H]`` and state_{t−1}.

        The controller is ``self.controller``'s LSTM cell on ``[x_t, r_{t−1}]`` (gates i, f,
        g, o as in ``torch.nn.LSTMCell``), with the input part of the gates precomputed.
        ``reset`` ``[B]`` bool, given when the compiled memory step applies (the caller
        checked it and the state's shapes): the rows whose memory state (the entries of
        ``_KERNEL_RESET``) that step reads as zero (not zeroed in ``state``).
        Returns (``[h_t, r_t]``, state_t).
        """
        weight_reads, weight_h = recurrent_weights
        gates = torch.addmm(x_proj, state["read_vectors"].flatten(1), weight_reads)
        gates = torch.addmm(gates, state["controller_h"], weight_h)
        *_, c, _, h = _lstm_gates(gates, state["controller_c"])
        xi = self.interface_layer(h)
        # The memory step's three paths give the same values; they differ in what they
        # can differentiate and where they run.
        if reset is not None:
            # Numba kernel: the memory is detached (the paper's truncated gradient), so
            # the step needs no autograd graph and runs as one compiled pass on the CPU,
            # reading the reset rows as zero itself. forward checked that it applies
            # (CPU, float32/float64, detached state), which the kernel does not re-check.
            new = _memory_kernel.memory_step(xi, state, self.memory._epsilon, out, reset)
        elif self.detach_memory:
            # Fused: detached, but where the kernel cannot run (another device or dtype).
            # No gradient crosses the step boundary, so truncated_step computes L_t
            # without autograd and, on a detached state, runs the write, content and link
            # equations as a few fused autograd functions instead of one node per tensor op.
            new = self.memory.truncated_step(xi, state, out=out)
        else:
            # Plain: backpropagation through the memory across steps was asked for
            # (detach_memory=False), so every equation is recorded by autograd.
            new = self.memory.step(self.memory.interface(xi), state, out=out)
        new["controller_h"] = h
        new["controller_c"] = c
        out = torch.cat([h, new["read_vectors"].flatten(1)], dim=-1)
        return out, new

    @staticmethod
    def _reset(
        state: dict[str, torch.Tensor], is_init: torch.Tensor, keep: frozenset = frozenset()
    ) -> dict[str, torch.Tensor]:
        """Zero the state of the rows where ``is_init [B]`` is set (but the entries in
        ``keep``, left as they are: the compiled memory step reads them as zero itself)."""
        if not bool(is_init.any()):
            return state
        if keep:
            reset = DNCModule._reset({k: v for k, v in state.items() if k not in keep}, is_init)
            reset.update({k: v for k, v in state.items() if k in keep})
            return reset
        if bool(is_init.all()):
            # The large zero states (link, memory) as one zero sample broadcast over the
            # batch: no fresh [B, N, N] buffer to fault in (the step only reads them), and
            # each sample is still a plain matrix for the batched products.
            return {
                k: (
                    v.new_zeros((1, *v.shape[1:])).expand(v.shape)
                    if k in _BROADCAST_ZERO
                    else torch.zeros_like(v)
                )
                for k, v in state.items()
            }
        rows = None
        reset = {}
        for k, v in state.items():
            if k not in _BROADCAST_ZERO:
                reset[k] = torch.where(is_init.view(-1, *([1] * (v.dim() - 1))), 0.0, v)
                continue
            # The large states (the N × N link, the memory): only the reset rows are read
            # and written. Rows that hold zeros already (as the collector's primer leaves
            # them at an episode start) need no copy of the state; otherwise a copy with
            # those rows zeroed, the values (and gradient) of the torch.where above.
            if rows is None:
                rows = is_init.nonzero().squeeze(-1)
            if not v.requires_grad and not bool(v.index_select(0, rows).any()):
                reset[k] = v
            else:
                reset[k] = v.index_fill(0, rows, 0.0)
        return reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run one step (sequential mode) or every step of the last batch dim (recurrent).

        Training (recurrent mode, gradient on, and the compiled memory step applies) runs
        the whole window as one autograd node, :class:`_ControllerWindow`: with the memory
        detached between steps its backward is short enough to write out, where autograd
        would record ~15 nodes per step and replay them one by one. Every other call loops
        over the steps with :meth:`_step`, which picks one of the memory step's three paths.
        """
        batch_shape, x, init, recurrent = self._inputs(tensordict)
        steps, batch = x.shape[1], x.shape[0]
        state = self._carry(self._read_state(tensordict, batch_shape, x, recurrent))

        # In recurrent mode with a detached memory, each step writes its memory state straight
        # into the time slice of a [T, B, ...] buffer (contiguous per step, read as the next
        # step's state): no per-step allocation, no stacking; returned as [B, T, ...] views.
        buffers = {}
        if recurrent and self.detach_memory:
            buffers = {
                k: x.new_empty(steps, batch, *self._shapes[k])
                for k in STATE_KEYS
                if k != "read_vectors"
            }
        # On the compiled memory step the reset rows of the memory state are read as zero
        # there: no zeroed copy of the N × N link and the memory at an episode start.
        kernel_reset = self.detach_memory and _memory_kernel.supports(
            self.interface_layer.weight, state
        )
        keep = _KERNEL_RESET if kernel_reset else frozenset()
        if recurrent and kernel_reset and torch.is_grad_enabled():
            # Training: the whole window as one autograd node (see _ControllerWindow).
            cell, layer = self.controller, self.interface_layer
            h, c, r = _ControllerWindow.apply(
                x,
                cell.weight_ih,
                cell.weight_hh,
                cell.bias_ih,
                cell.bias_hh,
                layer.weight,
                layer.bias,
                state["controller_h"],
                state["controller_c"],
                init,
                {k: state[k] for k in STATE_KEYS},
                buffers,
                self.memory._epsilon,
            )
            tensordict.set(
                self.out_key, torch.cat([h, r.flatten(2)], -1).reshape(*batch_shape, -1)
            )
            values = {"controller_h": h, "controller_c": c, "read_vectors": r}
            values.update({k: v.transpose(0, 1) for k, v in buffers.items()})
            self._write_next(tensordict, batch_shape, values)
            return tensordict
        cell = self.controller
        x_proj = _input_part(x, cell.weight_ih, cell.bias_ih, cell.bias_hh)  # every step at once
        recurrent_weights = self._recurrent_weights()
        outputs, states = [], []
        for t in range(steps):
            flags = init[:, t]
            state = self._reset(state, flags, keep)
            dest = {k: v[t] for k, v in buffers.items()} or None
            out, new = self._step(
                x_proj[:, t], recurrent_weights, state, dest, flags if kernel_reset else None
            )
            outputs.append(out)
            states.append(new)
            state = self._carry(new)

        if recurrent:
            tensordict.set(self.out_key, torch.stack(outputs, 1).reshape(*batch_shape, -1))
            values = {
                name: buffers[name].transpose(0, 1)
                if name in buffers
                else torch.stack([s[name] for s in states], 1)
                for name in self.state_names
            }
        else:
            tensordict.set(self.out_key, outputs[0].reshape(*batch_shape, -1))
            values = states[0]
        self._write_next(tensordict, batch_shape, values)
        return tensordict

    def extra_repr(self) -> str:
        return (
            f"input_size={self.input_size}, hidden_size={self.hidden_size}, "
            f"state_key={self.state_key!r}, detach_memory={self.detach_memory}"
        )
