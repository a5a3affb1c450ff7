"""DNCMemory.truncated_step: the compiled step against the composition of tensor operations."""

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from memnav_rl.modules import DNCMemory, DNCModule, _memory_kernel
from memnav_rl.modules.memory import STATE_KEYS

F64 = torch.float64


def _warm_state(mem: DNCMemory, batch: int, g: torch.Generator, steps: int = 5) -> dict:
    """A non-trivial state: a few random reference steps from the empty memory."""
    state = mem.initial_state(batch)
    with torch.no_grad():
        for _ in range(steps):
            xi = 2 * torch.randn(batch, mem.interface_size, generator=g, dtype=mem.epsilon.dtype)
            state = mem.step(mem.interface(xi), state)
    return dict(state.items())


def _reference(mem, xi, state, weights):
    """Values of ``step(interface(xi))`` and the gradient of Σ weights∘r w.r.t. ξ."""
    leaf = xi.clone().requires_grad_()
    new = mem.step(mem.interface(leaf), state)
    (grad,) = torch.autograd.grad((new["read_vectors"] * weights).sum(), leaf)
    return {k: v.detach() for k, v in new.items()}, grad


def _kernel(mem, xi, state, weights, out=None):
    leaf = xi.clone().requires_grad_()
    new = mem.truncated_step(leaf, state, out=out)
    (grad,) = torch.autograd.grad((new["read_vectors"] * weights).sum(), leaf)
    return new, grad


@pytest.mark.parametrize("n, w, r", [(6, 3, 2), (16, 5, 3), (9, 4, 1), (1, 1, 1)])
def test_values_and_read_gradient_equal_the_tensor_composition(n, w, r):
    mem = DNCMemory(n, w, r).to(F64)
    g = torch.Generator().manual_seed(n * 100 + w * 10 + r)
    state = _warm_state(mem, 5, g)
    xi = 3 * torch.randn(5, mem.interface_size, generator=g, dtype=F64)
    xi[0] = 25.0  # softplus above torch's threshold of 20, saturated gates and modes
    weights = torch.randn(5, r, w, generator=g, dtype=F64)
    ref, ref_grad = _reference(mem, xi, state, weights)
    got, got_grad = _kernel(mem, xi, state, weights)
    for key in STATE_KEYS:
        torch.testing.assert_close(got[key], ref[key], atol=1e-12, rtol=0, msg=key)
    assert ref_grad.abs().sum() > 0
    torch.testing.assert_close(got_grad, ref_grad, atol=1e-12, rtol=0)
    # only the read vectors carry a gradient
    assert got["read_vectors"].requires_grad
    assert not any(got[k].requires_grad for k in STATE_KEYS if k != "read_vectors")


def test_gradcheck_of_the_compiled_step_float64():
    mem = DNCMemory(5, 3, 2).to(F64)
    g = torch.Generator().manual_seed(7)
    state = _warm_state(mem, 3, g)
    xi = torch.randn(3, mem.interface_size, generator=g, dtype=F64, requires_grad=True)
    assert _memory_kernel.supports(xi, state)
    assert torch.autograd.gradcheck(lambda x: mem.truncated_step(x, state)["read_vectors"], (xi,))


def test_float32_kernel_agrees_with_the_float32_composition():
    """Same precision, a different summation order: equal up to float32 rounding. (Against
    a float64 run both float32 paths may differ by whole slots: a near tie in the usages
    sorts the other way, so the comparison is at equal precision.)"""
    mem = DNCMemory(128, 32, 2)
    g = torch.Generator().manual_seed(3)
    state = _warm_state(mem, 16, g)
    xi = torch.randn(16, mem.interface_size, generator=g)
    weights = torch.randn(16, 2, 32, generator=g)
    ref, ref_grad = _reference(mem, xi, state, weights)
    got, got_grad = _kernel(mem, xi, state, weights)
    for key in STATE_KEYS:
        torch.testing.assert_close(got[key], ref[key], atol=1e-5, rtol=1e-4, msg=key)
    torch.testing.assert_close(got_grad, ref_grad, atol=1e-5, rtol=1e-4)


def test_broadcast_and_strided_states_and_out_buffers_give_the_same_step():
    mem = DNCMemory(7, 3, 2).to(F64)
    g = torch.Generator().manual_seed(11)
    xi = torch.randn(4, mem.interface_size, generator=g, dtype=F64)
    weights = torch.randn(4, 2, 3, generator=g, dtype=F64)
    # the zero state broadcast from one sample (what a reset of every row gives)
    zeros = mem.initial_state(4)
    broadcast = {k: v[:1].expand(v.shape) for k, v in zeros.items()}
    ref, ref_grad = _reference(mem, xi, dict(zeros.items()), weights)
    got, got_grad = _kernel(mem, xi, broadcast, weights)
    for key in STATE_KEYS:
        torch.testing.assert_close(got[key], ref[key], atol=1e-12, rtol=0)
    torch.testing.assert_close(got_grad, ref_grad, atol=1e-12, rtol=0)
    # a warm state given as time slices of [B, T, ...] tensors (not contiguous)
    state = _warm_state(mem, 4, g)
    strided = {k: torch.stack([torch.zeros_like(v), v], 1)[:, 1] for k, v in state.items()}
    assert not strided["link"].is_contiguous()
    ref, ref_grad = _reference(mem, xi, state, weights)
    # destinations: time slices of [T, B, ...] buffers (contiguous: written in place) and
    # of [B, T, ...] buffers (strided: filled by a copy)
    direct = {k: torch.empty(2, *v.shape, dtype=F64)[1] for k, v in state.items()}
    copied = {k: torch.empty(v.shape[0], 2, *v.shape[1:], dtype=F64)[:, 0] for k, v in state.items()}
    for out in (direct, copied):
        got, got_grad = _kernel(mem, xi, strided, weights, out=out)
        for key in STATE_KEYS:
            torch.testing.assert_close(got[key], ref[key], atol=1e-12, rtol=0)
            torch.testing.assert_close(out[key], ref[key], atol=1e-12, rtol=0)
        torch.testing.assert_close(got_grad, ref_grad, atol=1e-12, rtol=0)
    assert all(got is not None for got in direct.values())
    assert _kernel(mem, xi, strided, weights, out=direct)[0]["link"] is direct["link"]


@pytest.mark.parametrize("r", [1, 2, 3])
def test_window_steps_equal_the_reference_step_by_step(r):
    """WindowSteps (the training window's memory: T compiled steps into [T, B, ...] buffers,
    one backward for all) against T reference steps, each from the previous step's state
    with the flagged rows zeroed, and each step's ∂ξ by autograd."""
    mem = DNCMemory(6, 3, r).to(F64)
    g = torch.Generator().manual_seed(20 + r)
    batch, steps = 4, 3
    start = _warm_state(mem, batch, g)
    starts = torch.zeros(steps, batch, dtype=torch.bool)
    starts[1, 2] = starts[2, 0] = True  # episode starts inside the window
    xis = 2 * torch.randn(steps, batch, mem.interface_size, generator=g, dtype=F64)
    weights = torch.randn(steps, batch, r, 3, generator=g, dtype=F64)
    shapes = mem.state_shapes()
    kernel_keys = [k for k in STATE_KEYS if k != "read_vectors"]
    buffers = {k: torch.empty(steps, batch, *shapes[k], dtype=F64) for k in kernel_keys}
    reads = torch.empty(steps, batch, r, 3, dtype=F64)
    window = _memory_kernel.WindowSteps(start, buffers, reads, starts.numpy(), mem._epsilon)
    for t in range(steps):
        window.forward(t, xis[t])
    got_grad = window.backward(weights)
    state = dict(start)
    for t in range(steps):
        zeroed = {
            k: torch.where(starts[t].view(-1, *([1] * (v.dim() - 1))), 0.0, v)
            for k, v in state.items()
        }
        ref, ref_grad = _reference(mem, xis[t], zeroed, weights[t])
        for key in kernel_keys:
            torch.testing.assert_close(buffers[key][t], ref[key], atol=1e-12, rtol=0, msg=key)
        torch.testing.assert_close(reads[t], ref["read_vectors"], atol=1e-12, rtol=0)
        torch.testing.assert_close(got_grad[t], ref_grad, atol=1e-12, rtol=0)
        state = ref
    assert got_grad.abs().sum() > 0


def test_the_fallback_path_detaches_the_same_way():
    """Where the compiled step cannot run (a state that requires grad, a half dtype)."""
    mem = DNCMemory(6, 3, 2).to(F64)
    g = torch.Generator().manual_seed(5)
    state = _warm_state(mem, 3, g)
    needs_grad = {k: v.clone().requires_grad_() for k, v in state.items()}
    xi = torch.randn(3, mem.interface_size, generator=g, dtype=F64)
    assert _memory_kernel.supports(xi, state)
    assert not _memory_kernel.supports(xi, needs_grad)
    assert not _memory_kernel.supports(xi.to(torch.bfloat16), state)
    weights = torch.randn(3, 2, 3, generator=g, dtype=F64)
    got, got_grad = _kernel(mem, xi, state, weights)
    fallback, fallback_grad = _kernel(mem, xi, needs_grad, weights)
    for key in STATE_KEYS:
        torch.testing.assert_close(fallback[key], got[key], atol=1e-12, rtol=0)
        assert fallback[key].requires_grad == (key == "read_vectors")
    torch.testing.assert_close(fallback_grad, got_grad, atol=1e-12, rtol=0)


def test_a_wrong_interface_or_state_shape_is_named():
    mem = DNCMemory(4, 2, 1)
    state = dict(mem.initial_state(2).items())
    with pytest.raises(ValueError, match="interface_size=16"):
        mem.truncated_step(torch.zeros(2, 17), state)
    with pytest.raises(ValueError, match=r"got shape \(2, 3, 16\)"):
        mem.truncated_step(torch.zeros(2, 3, 16), state)
    with pytest.raises(ValueError, match="'link' has shape"):
        mem.truncated_step(torch.zeros(2, 16), {**state, "link": torch.zeros(2, 4, 5)})
    with pytest.raises(ValueError, match="missing 'usage'"):
        mem.truncated_step(torch.zeros(2, 16), {k: v for k, v in state.items() if k != "usage"})
    with pytest.raises(ValueError, match="'memory' has shape"):  # batch of 3 against 2
        mem.truncated_step(torch.zeros(3, 16), state)


# Two usages closer than this may sort either way: rounding differs between the two paths
# (about 1e-16 here), and the allocation weighting jumps where the sort order changes.
_TIE_GAP = 1e-9


def _orders_agree(ref_usage: torch.Tensor, got_usage: torch.Tensor) -> bool:
    """Whether both paths sorted the slots alike; if not, the cause must be a near tie.

    Args:
        ref_usage, got_usage: u_t of the two paths, ``[B, N]`` (already checked equal to
            within rounding). The allocation sorts them stably, ties to the lower index.
    """
    ref_order = torch.sort(ref_usage, dim=-1, stable=True).indices
    got_order = torch.sort(got_usage, dim=-1, stable=True).indices
    if torch.equal(ref_order, got_order):
        return True
    # Where the orders part, the slots each path put there must hold near-equal usages:
    # anything else is a wrong sort, not a tie.
    differ = ref_order != got_order
    gap = (ref_usage.gather(-1, ref_order) - ref_usage.gather(-1, got_order)).abs()
    assert bool((gap[differ] < _TIE_GAP).all()), f"orders part at a usage gap of {gap.max():.3g}"
    return False


@settings(max_examples=12)
@given(
    n=st.integers(1, 10),
    w=st.integers(1, 5),
    r=st.integers(1, 3),
    scale=st.sampled_from([0.5, 3.0, 10.0]),
    seed=st.integers(0, 2**16),
)
@example(n=10, w=1, r=1, scale=10.0, seed=1)  # a near tie at step 3 (CI saw it part the runs)
def test_a_long_compiled_run_tracks_the_reference_run(n, w, r, scale, seed):
    """30 steps: each compiled step equals the reference step from the same state (teacher
    forcing), and a free-running compiled run stays on the reference trajectory until the
    first near tie of two usages, where both sort orders are right and the runs may part."""
    g = torch.Generator().manual_seed(seed)
    mem = DNCMemory(n, w, r).to(F64)
    ref = dict(mem.initial_state(3).items())
    free = dict(ref)
    free_on_track, checked = True, 0
    for _ in range(30):
        xi = scale * torch.randn(3, mem.interface_size, generator=g, dtype=F64)
        new_ref = mem.step(mem.interface(xi), ref)
        forced = mem.truncated_step(xi, ref)
        torch.testing.assert_close(forced["usage"], new_ref["usage"], atol=1e-12, rtol=0)
        if _orders_agree(new_ref["usage"], forced["usage"]):
            checked += 1
            for key in STATE_KEYS:
                torch.testing.assert_close(forced[key], new_ref[key], atol=1e-12, rtol=0, msg=key)
        if free_on_track:
            free = mem.truncated_step(xi, free)
            torch.testing.assert_close(free["usage"], new_ref["usage"], atol=1e-9, rtol=0)
            free_on_track = _orders_agree(new_ref["usage"], free["usage"])
            if free_on_track:
                for key in STATE_KEYS:
                    torch.testing.assert_close(free[key], new_ref[key], atol=1e-9, rtol=0, msg=key)
        ref = new_ref
    # near ties are rare: most steps are compared in full
    assert checked >= 25, checked


def test_the_tie_check_still_catches_a_wrong_sort():
    """A sort order that differs at a clear usage gap is a failure, not a tie."""
    u = torch.tensor([[0.1, 0.5, 0.3]], dtype=F64)
    assert _orders_agree(u, u + 1e-14)
    near = torch.tensor([[0.1, 0.3 + 1e-12, 0.3]], dtype=F64)
    assert not _orders_agree(near, torch.tensor([[0.1, 0.3, 0.3 + 1e-12]], dtype=F64))
    with pytest.raises(AssertionError, match="usage gap"):
        _orders_agree(u, torch.tensor([[0.1, 0.2, 0.3]], dtype=F64))


def test_the_dnc_module_runs_the_compiled_step_when_memory_is_detached(monkeypatch):
    calls = []
    original = _memory_kernel.memory_step

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(_memory_kernel, "memory_step", counting)

    for detach, expected in ((True, 1), (False, 0)):
        calls.clear()
        module = DNCModule(5, 8, 6, 3, 2, detach_memory=detach)
        td = TensorDict(
            dnc_input=torch.randn(2, 5), is_init=torch.ones(2, 1, dtype=torch.bool), batch_size=[2]
        )
        module(td)
        assert len(calls) == expected


def test_a_recurrent_window_gives_the_same_parameter_gradients_with_and_without_it(monkeypatch):
    """The whole DNC module over a [B, T] window, mid-window reset included."""
    from torchrl.modules import set_recurrent_mode

    torch.manual_seed(0)
    module = DNCModule(5, 8, 6, 3, 2).to(F64)
    batch, steps = 3, 5
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True
    td = TensorDict(
        dnc_input=torch.randn(batch, steps, 5, dtype=F64), is_init=is_init, batch_size=[batch, steps]
    )
    results = []
    for compiled in (True, False):
        if not compiled:
            monkeypatch.setattr(_memory_kernel, "supports", lambda xi, state: False)
        module.zero_grad()
        with set_recurrent_mode(True):
            out = module(td.clone())
        out["dnc_output"].pow(2).sum().backward()
        grads = {n: p.grad.clone() for n, p in module.named_parameters()}
        states = {k: out["next", "dnc", k].detach().clone() for k in STATE_KEYS}
        results.append((out["dnc_output"].detach(), states, grads))
    (y0, s0, g0), (y1, s1, g1) = results
    torch.testing.assert_close(y0, y1, atol=1e-12, rtol=0)
    for key in STATE_KEYS:
        torch.testing.assert_close(s0[key], s1[key], atol=1e-12, rtol=0)
    assert all(g.abs().sum() > 0 for g in g1.values())
    for name in g0:
        torch.testing.assert_close(g0[name], g1[name], atol=1e-12, rtol=0, msg=name)


def test_without_gradient_the_step_runs_without_an_autograd_node(monkeypatch):
    """Acting (no_grad, or a ξ that needs no gradient): the same compiled pass, the same
    state_t, but no autograd Function and nothing kept for a backward pass."""
    mem = DNCMemory(9, 4, 2).to(F64)
    g = torch.Generator().manual_seed(21)
    state = _warm_state(mem, 4, g)
    xi = torch.randn(4, mem.interface_size, generator=g, dtype=F64)
    ref = mem.truncated_step(xi.clone().requires_grad_(), state)

    def refuse(*args, **kwargs):
        raise AssertionError("the autograd Function ran without a gradient to compute")

    monkeypatch.setattr(_memory_kernel._MemoryStep, "apply", refuse)
    out = {k: torch.empty(2, *v.shape, dtype=F64)[1] for k, v in state.items()}
    with torch.no_grad():
        got_no_grad = mem.truncated_step(xi.clone().requires_grad_(), state, out=out)
    got_constant = mem.truncated_step(xi, state)
    for got in (got_no_grad, got_constant):
        for key in STATE_KEYS:
            assert torch.equal(got[key], ref[key].detach()), key
            assert not got[key].requires_grad and got[key].grad_fn is None
    assert got_no_grad["link"] is out["link"]
    with pytest.raises(AssertionError, match="autograd Function"):
        mem.truncated_step(xi.clone().requires_grad_(), state)
