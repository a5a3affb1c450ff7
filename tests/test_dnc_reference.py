"""DNCModule against an independent pure-torch DNC loop (nn.LSTMCell + DNCMemory.step).

The reference zeroes the whole state with ``torch.where`` at every episode start, runs the
controller as ``torch.nn.LSTMCell`` on ``[x_t, r_{t−1}]``, the memory as the composition
of tensor operations (:meth:`DNCMemory.step`) and detaches the memory state between steps.
The module (compiled memory step, resets read as zero inside it, gates as two products)
must give the same outputs, the same next states and the same gradient of every parameter
over a window with resets in the middle, from a state that is not zero on the reset rows.
"""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from memnav_rl.modules import DNCModule, _memory_kernel
from memnav_rl.modules.dnc import CONTROLLER_KEYS, MEMORY_STATE_KEYS

NAMES = MEMORY_STATE_KEYS + CONTROLLER_KEYS
TOLERANCE = {torch.float64: 1e-10, torch.float32: 1e-5}


def _reference(module: DNCModule, x, is_init, state):
    """Outputs ``[B, T, H + R·W]``, next states ``{name: [B, T, ...]}``, from ``state``."""
    outs, nexts = [], []
    for t in range(x.shape[1]):
        state = {
            k: torch.where(is_init[:, t].view(-1, *([1] * (v.dim() - 1))), 0.0, v)
            for k, v in state.items()
        }
        inp = torch.cat([x[:, t], state["read_vectors"].flatten(1)], -1)
        h, c = module.controller(inp, (state["controller_h"], state["controller_c"]))
        xi = module.interface_layer(h)
        new = module.memory.step(module.memory.interface(xi), state)
        new = dict(new)
        new["controller_h"], new["controller_c"] = h, c
        outs.append(torch.cat([h, new["read_vectors"].flatten(1)], -1))
        nexts.append(new)
        state = {k: (v.detach() if k in MEMORY_STATE_KEYS else v) for k, v in new.items()}
    return torch.stack(outs, 1), {k: torch.stack([n[k] for n in nexts], 1) for k in NAMES}


def _case(dtype, batch=4, steps=6, seed=0):
    torch.manual_seed(seed)
    module = DNCModule(5, 8, 7, 4, 2, in_key="x", out_key="y").to(dtype)
    g = torch.Generator().manual_seed(seed + 1)
    x = torch.randn(batch, steps, 5, generator=g, dtype=dtype)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[0, 0] = True  # a reset at the window's start ...
    is_init[1, 2] = True  # ... and in the middle, one row or several
    is_init[2, 4] = is_init[3, 4] = is_init[1, 4] = True
    # a warm (non-zero) window-start state, zero nowhere: resets must not read it
    with torch.no_grad():
        warm = TensorDict({"x": torch.randn(batch, 3, 5, generator=g, dtype=dtype)}, [batch, 3])
        warm["is_init"] = torch.zeros(batch, 3, 1, dtype=torch.bool)
        warm["is_init"][:, 0] = True
        with set_recurrent_mode(True):
            warm = module(warm)
    start = {k: warm["next", "dnc", k][:, -1].clone() for k in NAMES}
    assert all(v.abs().amax() > 0 for v in start.values())
    return module, x, is_init, start


def _grads(module, loss):
    module.zero_grad()
    loss.backward()
    return {n: p.grad.clone() for n, p in module.named_parameters()}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_recurrent_window_with_mid_resets_equals_the_pure_torch_loop(dtype):
    module, x, is_init, start = _case(dtype)
    assert _memory_kernel.supports(module.interface_layer.weight, start)
    weights = torch.randn(x.shape[0], x.shape[1], module.output_size, dtype=dtype)
    ref_y, ref_next = _reference(module, x, is_init, start)
    ref_grads = _grads(module, (ref_y * weights).sum())

    steps = x.shape[1]
    td = TensorDict({"x": x, "is_init": is_init}, [x.shape[0], steps])
    for k, v in start.items():
        td["dnc", k] = v.unsqueeze(1).expand(-1, steps, *v.shape[1:])
    with set_recurrent_mode(True):
        out = module(td)
    got_grads = _grads(module, (out["y"] * weights).sum())

    tol = TOLERANCE[dtype]
    torch.testing.assert_close(out["y"], ref_y.detach(), atol=tol, rtol=tol)
    for k in NAMES:
        torch.testing.assert_close(
            out["next", "dnc", k], ref_next[k].detach(), atol=tol, rtol=tol, msg=k
        )
    assert all(g.abs().sum() > 0 for g in ref_grads.values())
    for name, grad in ref_grads.items():
        torch.testing.assert_close(got_grads[name], grad, atol=tol, rtol=tol, msg=name)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sequential_steps_with_resets_equal_the_pure_torch_loop(dtype):
    """The acting path (one step per call, no gradient), carrying the state as a collector does."""
    module, x, is_init, start = _case(dtype, seed=3)
    with torch.no_grad():
        ref_y, ref_next = _reference(module, x, is_init, start)
        state = TensorDict(start, [x.shape[0]])
        for t in range(x.shape[1]):
            td = TensorDict({"x": x[:, t], "is_init": is_init[:, t], "dnc": state}, [x.shape[0]])
            td = module(td)
            tol = TOLERANCE[dtype]
            torch.testing.assert_close(td["y"], ref_y[:, t], atol=tol, rtol=tol)
            for k in NAMES:
                torch.testing.assert_close(
                    td["next", "dnc", k], ref_next[k][:, t], atol=tol, rtol=tol, msg=k
                )
            state = td["next", "dnc"]


def test_the_compiled_step_reads_reset_rows_as_zero_without_reading_them(monkeypatch):
    """``truncated_step(..., reset=)`` equals the step of the state zeroed on those rows,
    whatever those rows hold (NaN here), on the compiled and on the fallback path."""
    module, _, _, start = _case(torch.float64, seed=5)
    memory = module.memory
    state = {k: start[k] for k in MEMORY_STATE_KEYS}
    reset = torch.tensor([False, True, False, True])
    zeroed = {
        k: torch.where(reset.view(-1, *([1] * (v.dim() - 1))), 0.0, v) for k, v in state.items()
    }
    poisoned = {
        k: torch.where(reset.view(-1, *([1] * (v.dim() - 1))), torch.nan, v)
        for k, v in state.items()
    }
    g = torch.Generator().manual_seed(6)
    xi = torch.randn(4, memory.interface_size, generator=g, dtype=torch.float64)
    weights = torch.randn(4, memory.num_reads, memory.word_size, generator=g, dtype=torch.float64)
    results = []
    for st, flags in ((zeroed, None), (poisoned, reset), (zeroed, reset)):
        leaf = xi.clone().requires_grad_()
        new = memory.truncated_step(leaf, st, reset=flags)
        (grad,) = torch.autograd.grad((new["read_vectors"] * weights).sum(), leaf)
        results.append(({k: v.detach() for k, v in new.items()}, grad))
    ref, ref_grad = results[0]
    for got, got_grad in results[1:]:
        for k in MEMORY_STATE_KEYS:
            assert torch.equal(got[k], ref[k]), k
        assert torch.equal(got_grad, ref_grad)
    # the fallback (tensor operations) path takes the same flags
    monkeypatch.setattr(_memory_kernel, "supports", lambda xi, state: False)
    new = memory.truncated_step(xi, poisoned, reset=reset)
    for k in MEMORY_STATE_KEYS:
        torch.testing.assert_close(new[k], ref[k], atol=1e-12, rtol=0, msg=k)
    with pytest.raises(ValueError, match="reset must be a bool tensor of shape"):
        memory.truncated_step(xi, state, reset=torch.ones(3, dtype=torch.bool))


def test_training_runs_the_window_node_with_the_reference_input_and_state_gradients(monkeypatch):
    """A recurrent call with gradient is one ``_ControllerWindow`` node (acting is not); its
    hand-written backward through time gives the pure-torch loop's gradient w.r.t. the input
    and the window-start controller state too, across mid-window resets, for a loss on the
    output and on the next states. (Finite differences do not apply: the truncated gradient
    leaves out, by design, the path through the memory state between steps.)"""
    from memnav_rl.modules import dnc as dnc_module

    calls = []
    original = dnc_module._ControllerWindow.apply

    def counting(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(dnc_module._ControllerWindow, "apply", counting)
    module, x, is_init, start = _case(torch.float64, seed=8)
    batch, steps = x.shape[:2]
    g = torch.Generator().manual_seed(9)
    w_y = torch.randn(batch, steps, module.output_size, generator=g, dtype=torch.float64)
    w_c = torch.randn(batch, steps, module.hidden_size, generator=g, dtype=torch.float64)
    w_r = torch.randn(batch, steps, 2, 4, generator=g, dtype=torch.float64)

    def gradients(run):
        leaves = [x.clone().requires_grad_()] + [
            start[k].clone().requires_grad_() for k in CONTROLLER_KEYS
        ]
        y, c, r = run(*leaves)
        loss = (y * w_y).sum() + (c * w_c).sum() + (r * w_r).sum()
        return torch.autograd.grad(loss, leaves)

    def reference(x, h0, c0):
        state = dict(start, controller_h=h0, controller_c=c0)
        y, nexts = _reference(module, x, is_init, state)
        return y, nexts["controller_c"], nexts["read_vectors"]

    def window(x, h0, c0):
        td = TensorDict({"x": x, "is_init": is_init}, [batch, steps])
        for k, v in dict(start, controller_h=h0, controller_c=c0).items():
            td["dnc", k] = v.unsqueeze(1).expand(-1, steps, *v.shape[1:])
        with set_recurrent_mode(True):
            out = module(td)
        return out["y"], out["next", "dnc", "controller_c"], out["next", "dnc", "read_vectors"]

    want = gradients(reference)
    got = gradients(window)
    assert calls
    for name, a, b in zip(("x", "h0", "c0"), got, want):
        assert b.abs().sum() > 0
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10, msg=name)
    # the reset rows of the window start get no gradient
    assert got[1][0].abs().sum() == 0 and got[2][0].abs().sum() == 0
    calls.clear()
    with torch.no_grad():
        window(x, start["controller_h"], start["controller_c"])
    assert not calls
