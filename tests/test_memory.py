"""DNCMemory: invariants over many random steps, scripted writes, freeing, gradients."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from memnav_rl.modules import DNCMemory
from memnav_rl.modules import addressing as A
from memnav_rl.modules.memory import STATE_KEYS

TOL = 1e-5


def _check_invariants(state, n):
    u = state["usage"]
    assert ((u >= 0) & (u <= 1 + TOL)).all(), "usage outside [0, 1]"
    a = A.allocation(u.clamp(0, 1))
    assert (a >= 0).all() and (a.sum(-1) <= 1 + TOL).all(), "allocation outside the simplex"
    link = state["link"]
    assert ((link >= 0) & (link <= 1 + TOL)).all(), "link outside [0, 1]"
    assert (torch.diagonal(link, dim1=-2, dim2=-1) == 0).all(), "link diagonal not exactly 0"
    assert (link.sum(-1) <= 1 + TOL).all() and (link.sum(-2) <= 1 + TOL).all()
    p = state["precedence"]
    assert (p >= -TOL).all() and (p.sum(-1) <= 1 + TOL).all(), "precedence sum > 1"
    assert (state["read_weights"] >= -TOL).all()
    assert (state["read_weights"].sum(-1) <= 1 + TOL).all(), "read weighting sum > 1"
    assert (state["write_weights"].sum(-1) <= 1 + TOL).all()
    for key in STATE_KEYS:
        assert torch.isfinite(state[key]).all(), key


@settings(max_examples=8, deadline=None)
@given(
    n=st.integers(1, 12),
    w=st.integers(1, 6),
    r=st.integers(1, 3),
    scale=st.sampled_from([0.5, 3.0, 10.0]),
    seed=st.integers(0, 2**16),
)
def test_invariants_hold_over_many_random_steps(n, w, r, scale, seed):
    g = torch.Generator().manual_seed(seed)
    mem = DNCMemory(n, w, r)
    state = mem.initial_state(4)
    for _ in range(30):
        xi = scale * torch.randn(4, mem.interface_size, generator=g)
        state = mem(xi, state)
        _check_invariants(state, n)


def test_allocation_is_zero_when_memory_is_full():
    mem = DNCMemory(6, 3, 2)
    state = mem.initial_state(2)
    state["usage"] = torch.ones(2, 6)
    xi = torch.zeros(2, mem.interface_size)
    # free gates at sigmoid(-30) ≈ 0: nothing freed, usage stays 1, allocation is 0
    parts = mem.interface(xi)._replace(free_gates=torch.zeros(2, 2))
    u = A.usage(
        state["usage"],
        state["write_weights"][:, 0],
        A.retention(parts.free_gates, state["read_weights"]),
    )
    torch.testing.assert_close(u, torch.ones(2, 6))
    assert A.allocation(u).abs().max() == 0


def _interface(mem, batch, **overrides):
    """A neutral interface (no write, content reads) with some parts replaced."""
    r, w = mem.num_reads, mem.word_size
    base = mem.interface(torch.zeros(batch, mem.interface_size))._replace(
        free_gates=torch.zeros(batch, r),
        allocation_gate=torch.ones(batch, 1),
        write_gate=torch.zeros(batch, 1),
        erase=torch.zeros(batch, w),
    )
    return base._replace(**overrides)


def test_scripted_allocation_writes_fill_slots_in_order_and_link_them():
    """Allocation-only writes go to slots 0, 1, 2; forward/backward reads follow the order."""
    n, w = 6, 3
    mem = DNCMemory(n, w, num_reads=2)
    state = mem.initial_state(1)
    words = torch.eye(w).unsqueeze(0)  # write e_0, e_1, e_2
    for slot in range(3):
        parts = _interface(
            mem, 1, write_gate=torch.ones(1, 1), write_vector=words[:, slot], erase=torch.ones(1, w)
        )
        state = mem.step(parts, state)
        assert state["write_weights"][0, 0].argmax() == slot
        torch.testing.assert_close(state["write_weights"][0, 0, slot], torch.tensor(1.0))
    expected_link = torch.zeros(n, n)
    expected_link[1, 0] = expected_link[2, 1] = 1
    torch.testing.assert_close(state["link"][0], expected_link)
    torch.testing.assert_close(state["memory"][0, :3], torch.eye(w))
    torch.testing.assert_close(state["usage"][0], torch.tensor([1, 1, 0, 0, 0, 0.0]))

    # Head 0 sits on slot 0, head 1 on slot 2; head 0 reads forward, head 1 backward.
    state["read_weights"] = torch.zeros(1, 2, n)
    state["read_weights"][0, 0, 0] = state["read_weights"][0, 1, 2] = 1
    modes = torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]])
    state = mem.step(_interface(mem, 1, read_modes=modes), state)
    rw = state["read_weights"][0]
    torch.testing.assert_close(rw[0], torch.eye(n)[1])  # forward 0 → 1
    torch.testing.assert_close(rw[1], torch.eye(n)[1])  # backward 2 → 1
    torch.testing.assert_close(state["read_vectors"][0], words[0, [1, 1]])


def test_full_free_empties_usage():
    n = 4
    mem = DNCMemory(n, 2, num_reads=n)
    state = mem.initial_state(1)
    state["usage"] = torch.ones(1, n)
    state["read_weights"] = torch.eye(n).unsqueeze(0)  # every slot was read by one head
    parts = _interface(mem, 1, free_gates=torch.ones(1, n))
    new = mem.step(parts, state)
    assert new["usage"].abs().max() == 0
    # a partial free (two heads on slots 1 and 3) empties exactly those slots
    mem2 = DNCMemory(n, 2, num_reads=2)
    state2 = mem2.initial_state(1)
    state2["usage"] = torch.ones(1, n)
    state2["read_weights"] = torch.eye(n)[[1, 3]].unsqueeze(0)
    new2 = mem2.step(_interface(mem2, 1, free_gates=torch.ones(1, 2)), state2)
    torch.testing.assert_close(new2["usage"][0], torch.tensor([1.0, 0.0, 1.0, 0.0]))


def test_no_nan_in_outputs_or_gradients_from_all_zero_memory():
    mem = DNCMemory(8, 4, 2)
    state = mem.initial_state(3)
    for key in STATE_KEYS:
        state[key] = state[key].clone().requires_grad_()
    leaves = {k: state[k] for k in STATE_KEYS}
    xi = torch.randn(3, mem.interface_size, generator=torch.Generator().manual_seed(0))
    xi.requires_grad_()
    new = mem(xi, state)
    loss = sum((new[k] * torch.randn_like(new[k])).sum() for k in STATE_KEYS)
    loss.backward()
    for key in STATE_KEYS:
        assert torch.isfinite(new[key]).all(), key
        if key != "read_vectors":  # r_{t-1} feeds the controller, not the memory step
            assert torch.isfinite(leaves[key].grad).all(), key
    assert torch.isfinite(xi.grad).all() and xi.grad.abs().sum() > 0


def test_gradcheck_one_whole_memory_step_float64():
    n, w, r = 4, 3, 2
    mem = DNCMemory(n, w, r).to(torch.float64)
    g = torch.Generator().manual_seed(1)

    def rnd(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    xi = torch.randn(2, mem.interface_size, generator=g, dtype=torch.float64)
    memory = torch.randn(2, n, w, generator=g, dtype=torch.float64)
    usage = torch.tensor([[0.1, 0.5, 0.3, 0.8], [0.9, 0.2, 0.6, 0.4]], dtype=torch.float64)
    link = rnd(2, n, n) / n
    link.diagonal(dim1=-2, dim2=-1).zero_()
    prec = rnd(2, n) / n
    read_w = rnd(2, r, n) / n
    write_w = rnd(2, 1, n) / n
    inputs = [t.requires_grad_() for t in (xi, memory, usage, link, prec, read_w, write_w)]

    def step(xi, memory, usage, link, prec, read_w, write_w):
        state = dict(zip(STATE_KEYS, (memory, usage, link, prec, read_w, write_w)))
        state["read_vectors"] = torch.zeros(2, r, w, dtype=torch.float64)
        out = mem.step(mem.interface(xi), state)
        return tuple(out[k] for k in STATE_KEYS)

    assert torch.autograd.gradcheck(step, inputs)


def test_to_float64_moves_constants_and_initial_state():
    mem = DNCMemory(5, 3, 2).to(torch.float64)
    assert all(b.dtype == torch.float64 for b in mem.buffers())
    state = mem.initial_state(2)
    assert all(state[k].dtype == torch.float64 for k in STATE_KEYS)
    out = mem(torch.randn(2, mem.interface_size, dtype=torch.float64), state)
    assert all(out[k].dtype == torch.float64 for k in STATE_KEYS)


def test_interface_split_sizes_and_ranges():
    mem = DNCMemory(7, 5, 3)
    assert mem.interface_size == 3 * 5 + 3 * 5 + 5 * 3 + 3
    parts = mem.interface(10 * torch.randn(4, mem.interface_size))
    assert parts.read_keys.shape == (4, 3, 5) and parts.write_key.shape == (4, 1, 5)
    assert (parts.read_strengths >= 1).all() and (parts.write_strength >= 1).all()
    for gate in (parts.erase, parts.free_gates, parts.allocation_gate, parts.write_gate):
        assert ((gate >= 0) & (gate <= 1)).all()
    torch.testing.assert_close(parts.read_modes.sum(-1), torch.ones(4, 3))


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="memory_size"):
        DNCMemory(0)
    mem = DNCMemory(4, 2, 1)
    with pytest.raises(ValueError, match="interface_size"):
        mem(torch.zeros(2, mem.interface_size + 1), mem.initial_state(2))
    state = mem.initial_state(2)
    state["link"] = torch.zeros(2, 4, 5)
    with pytest.raises(ValueError, match="'link' has shape"):
        mem(torch.zeros(2, mem.interface_size), state)


def test_fused_detached_step_equals_differentiable_step_values_and_gradients():
    """link_grad=False on a detached state (the fused link pass) changes no value or gradient."""
    mem = DNCMemory(6, 3, 2).to(torch.float64)
    g = torch.Generator().manual_seed(4)
    state = mem.initial_state(4)
    with torch.no_grad():  # a non-trivial state: a few random steps
        for _ in range(4):
            xi = torch.randn(4, mem.interface_size, generator=g, dtype=torch.float64)
            state = mem.step(mem.interface(xi), state)
    xi = torch.randn(4, mem.interface_size, generator=g, dtype=torch.float64)
    weights = {k: torch.randn(state[k].shape, generator=g, dtype=torch.float64) for k in STATE_KEYS}
    results = []
    for link_grad in (True, False):
        leaf = xi.clone().requires_grad_()
        new = mem.step(mem.interface(leaf), dict(state.items()), link_grad=link_grad)
        loss = sum((new[k] * weights[k]).sum() for k in STATE_KEYS if k != "link")
        (grad,) = torch.autograd.grad(loss, leaf)
        results.append(({k: new[k].detach() for k in STATE_KEYS}, grad))
    (ref, ref_grad), (got, got_grad) = results
    for key in STATE_KEYS:
        torch.testing.assert_close(got[key], ref[key], atol=1e-12, rtol=0)
    assert ref_grad.abs().sum() > 0
    torch.testing.assert_close(got_grad, ref_grad, atol=1e-12, rtol=0)

    # and the fused step's own gradient against finite differences
    def fused(leaf):
        new = mem.step(mem.interface(leaf), dict(state.items()), link_grad=False)
        return tuple(new[k] for k in STATE_KEYS if k != "link")

    assert torch.autograd.gradcheck(fused, (xi.clone().requires_grad_(),))


def test_epsilon_is_exact_in_every_dtype():
    """Made in float64 and cast down: a cast up does not keep float32's rounding."""
    mem = DNCMemory(4, 2, 1, epsilon=1e-6)
    assert mem.epsilon.dtype == torch.float32
    assert mem.epsilon.item() == torch.tensor(1e-6, dtype=torch.float32).item()
    assert mem.to(torch.float64).epsilon.item() == 1e-6
    assert mem.to(torch.float32).to(torch.float64).epsilon.item() == 1e-6
