"""DNCModule: sequential vs recurrent mode, resets, what is detached, primer, dtype."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from memnav_rl.modules import DNCModule
from memnav_rl.modules.dnc import CONTROLLER_KEYS, MEMORY_STATE_KEYS

B, T, D = 3, 6, 5


def _module(**kw):
    torch.manual_seed(0)
    return DNCModule(
        D, hidden_size=8, memory_size=7, word_size=4, num_reads=2, in_key="x", out_key="y", **kw
    )


def _sequence(seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, D, generator=g)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[0, 3] = True  # a reset in the middle of row 0
    is_init[2, 4] = True
    return x, is_init


def _run_sequential(module, x, is_init):
    """Step by step, carrying ("next", "dnc") into the next step's ("dnc")."""
    outs, nexts = [], []
    state = None
    for t in range(x.shape[1]):
        td = TensorDict({"x": x[:, t], "is_init": is_init[:, t]}, [x.shape[0]])
        if state is not None:
            td["dnc"] = state
        td = module(td)
        outs.append(td["y"])
        nexts.append(td["next", "dnc"])
        state = td["next", "dnc"]
    return torch.stack(outs, 1), torch.stack(nexts, 1)


def test_sequential_steps_equal_one_recurrent_call_with_mid_reset():
    module = _module()
    x, is_init = _sequence()
    y_seq, next_seq = _run_sequential(module, x, is_init)
    td = TensorDict({"x": x, "is_init": is_init}, [B, T])
    # the recurrent call takes the state of the first step only (here the zero state)
    zeros = module.initial_state(B * T, x)
    td["dnc"] = TensorDict({k: v.reshape(B, T, *v.shape[1:]) for k, v in zeros.items()}, [B, T])
    with set_recurrent_mode(True):
        out = module(td)
    torch.testing.assert_close(out["y"], y_seq, atol=1e-5, rtol=1e-5)
    for key in MEMORY_STATE_KEYS + CONTROLLER_KEYS:
        torch.testing.assert_close(out["next", "dnc", key], next_seq[key], atol=1e-5, rtol=1e-5)


def test_recurrent_call_starts_from_the_first_steps_state():
    module = _module()
    x, is_init = _sequence(1)
    is_init[:, 0] = False
    # a non-trivial starting state: the state after running 4 warm-up steps
    warm_x, warm_init = _sequence(2)
    _, warm = _run_sequential(module, warm_x[:, :4], warm_init[:, :4])
    start = warm[:, -1]
    seq_td = TensorDict({"x": x[:, 0], "is_init": is_init[:, 0], "dnc": start}, [B])
    first = module(seq_td)["y"]
    td = TensorDict({"x": x, "is_init": is_init, "dnc": start.unsqueeze(1).expand(B, T)}, [B, T])
    with set_recurrent_mode(True):
        out = module(td.clone())
    torch.testing.assert_close(out["y"][:, 0], first, atol=1e-6, rtol=1e-6)
    # and a garbage state at steps 1.. is ignored: only the first step's is read
    td2 = td.clone()
    td2["dnc", "memory"][:, 1:] = 1e3
    with set_recurrent_mode(True):
        out2 = module(td2)
    torch.testing.assert_close(out2["y"], out["y"])


def test_reads_of_previous_step_feed_the_controller():
    """h_t, c_t are torch's LSTMCell (the module's own weights) on [x_t, r_{t−1}]."""
    module = _module()
    x, is_init = _sequence()
    _, nexts = _run_sequential(module, x[:, :3], is_init[:, :3])
    read_width = module.memory.num_reads * module.memory.word_size
    zeros = torch.zeros(B, module.hidden_size)
    prev_reads, prev_h, prev_c = torch.zeros(B, read_width), zeros, zeros  # reset at t = 0
    for t in range(3):
        with torch.no_grad():
            h, c = module.controller(torch.cat([x[:, t], prev_reads], -1), (prev_h, prev_c))
        torch.testing.assert_close(nexts[:, t]["controller_h"], h, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(nexts[:, t]["controller_c"], c, atol=1e-6, rtol=1e-6)
        prev_reads = nexts[:, t]["read_vectors"].flatten(1)
        prev_h, prev_c = h, c


def test_is_init_resets_state_to_zero():
    module = _module()
    x, is_init = _sequence()
    _, nexts = _run_sequential(module, x[:, :3], is_init[:, :3])
    used = nexts[:, -1]
    assert used["memory"].abs().sum() > 0
    xt = torch.randn(B, D)
    reset = torch.ones(B, 1, dtype=torch.bool)
    a = module(TensorDict({"x": xt, "is_init": reset, "dnc": used}, [B]))
    b = module(TensorDict({"x": xt, "is_init": reset}, [B]))  # missing state reads as zeros
    torch.testing.assert_close(a["y"], b["y"])
    c = module(TensorDict({"x": xt, "is_init": ~reset, "dnc": used}, [B]))
    assert (c["y"] - a["y"]).abs().max() > 1e-4


@pytest.mark.parametrize("detach", [True, False])
def test_detach_memory_stops_gradients_through_memory_state_only(detach):
    module = _module(detach_memory=detach)
    x, is_init = _sequence()
    is_init[:] = False
    _, nexts = _run_sequential(module, x[:, :2], torch.ones(B, 2, 1, dtype=torch.bool))
    start = nexts[:, -1].apply(lambda v: v.detach().clone().requires_grad_())
    td = TensorDict({"x": x, "is_init": is_init, "dnc": start.unsqueeze(1).expand(B, T)}, [B, T])
    leaves = {k: start[k] for k in MEMORY_STATE_KEYS + CONTROLLER_KEYS}
    with set_recurrent_mode(True):
        out = module(td)
    out["y"][:, -1].sum().backward()
    for key in CONTROLLER_KEYS:  # BPTT through the controller is kept in both settings
        assert leaves[key].grad is not None and leaves[key].grad.abs().sum() > 0
    for key in ("memory", "usage", "link", "read_weights", "read_vectors"):
        grad = leaves[key].grad
        if detach:
            assert grad is None or grad.abs().sum() == 0, key
        else:
            assert grad is not None and grad.abs().sum() > 0, key


def test_wrong_state_or_input_shape_raises():
    module = _module()
    td = TensorDict({"x": torch.randn(B, D), "is_init": torch.zeros(B, 1, dtype=torch.bool)}, [B])
    td["dnc", "link"] = torch.zeros(B, 7, 6)
    with pytest.raises(ValueError, match="'link'"):
        module(td)
    with pytest.raises(ValueError, match="input_size"):
        module(TensorDict({"x": torch.randn(B, D + 1)}, [B]))


def test_primer_specs_match_the_state_and_follow_dtype():
    module = _module()
    primer = module.make_tensordict_primer()
    specs = primer.primers["dnc"]
    assert set(specs.keys()) == set(MEMORY_STATE_KEYS + CONTROLLER_KEYS)
    for key, shape in module.state_shapes().items():
        assert tuple(specs[key].shape) == shape
    assert tuple(specs["link"].shape) == (7, 7) and tuple(specs["write_weights"].shape) == (1, 7)
    module = module.to(torch.float64)
    assert module.make_tensordict_primer().primers["dnc", "memory"].dtype == torch.float64
    assert all(b.dtype == torch.float64 for b in module.buffers())
    td = TensorDict({"x": torch.randn(B, D, dtype=torch.float64)}, [B])
    assert module(td)["next", "dnc", "link"].dtype == torch.float64


# --- configurable keys, two DNCs in one model, a missing "is_init" ---------------------------


def _pair():
    torch.manual_seed(1)
    a = DNCModule(D, 8, 7, 4, 2, in_key="x", out_key="ya", state_key="dnc_a")
    torch.manual_seed(2)
    b = DNCModule(D, 8, 5, 3, 1, in_key="x", out_key="yb", state_key=("nested", "dnc_b"))
    return a, b


def _run_carrying(module, x, is_init, out_keys):
    """Step by step, carrying every ("next", ...) entry into the next step's root."""
    outs = {k: [] for k in out_keys}
    carried = None
    for t in range(x.shape[1]):
        td = TensorDict({"x": x[:, t], "is_init": is_init[:, t]}, [x.shape[0]])
        if carried is not None:
            td.update(carried)
        td = module(td)
        for k in out_keys:
            outs[k].append(td[k])
        carried = td["next"]
    return {k: torch.stack(v, 1) for k, v in outs.items()}, carried


def test_two_dncs_with_their_own_prefixes_keep_separate_states():
    from tensordict.nn import TensorDictSequential

    from memnav_rl.modules import recurrent_state_keys

    a, b = _pair()
    x, is_init = _sequence()
    both = TensorDictSequential(a, b)
    assert len(recurrent_state_keys(both)) == 18
    together, carried = _run_carrying(both, x, is_init, ["ya", "yb"])
    alone_a, carried_a = _run_carrying(a, x, is_init, ["ya"])
    alone_b, carried_b = _run_carrying(b, x, is_init, ["yb"])
    torch.testing.assert_close(together["ya"], alone_a["ya"], rtol=0, atol=0)
    torch.testing.assert_close(together["yb"], alone_b["yb"], rtol=0, atol=0)
    assert carried["dnc_a", "link"].shape == (B, 7, 7)
    assert carried["nested", "dnc_b", "link"].shape == (B, 5, 5)
    torch.testing.assert_close(carried["dnc_a"], carried_a["dnc_a"], rtol=0, atol=0)
    torch.testing.assert_close(carried["nested", "dnc_b"], carried_b["nested", "dnc_b"], rtol=0, atol=0)
    # the recurrent call of the pair equals the step-by-step outputs
    td = TensorDict({"x": x, "is_init": is_init}, [B, T])
    with set_recurrent_mode(True):
        out = both(td)
    torch.testing.assert_close(out["ya"], alone_a["ya"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["yb"], alone_b["yb"], atol=1e-5, rtol=1e-5)
    primer = a.make_tensordict_primer()
    assert set(primer.primers.keys(True, True)) == set(a.state_keys)


def test_two_dncs_under_one_prefix_are_refused():
    from tensordict.nn import TensorDictSequential

    from memnav_rl.modules import recurrent_state_keys

    a = DNCModule(D, 8, 7, 4, 2, in_key="x", out_key="ya")
    b = DNCModule(D, 8, 7, 4, 2, in_key="x", out_key="yb")
    with pytest.raises(ValueError, match="both keep state under"):
        recurrent_state_keys(TensorDictSequential(a, b))
    with pytest.raises(ValueError, match="state_key"):
        DNCModule(D, 8, 7, 4, 2, in_key=("dnc", "x"), out_key="y")
    with pytest.raises(TypeError, match="state_key"):
        DNCModule(D, 8, 7, 4, 2, in_key="x", out_key="y", state_key=())


def test_renamed_is_init_key_is_the_one_read():
    module = _module(is_init_key="first", state_key="m")
    x, is_init = _sequence()
    _, nexts = _run_sequential(_module(), x[:, :3], is_init[:, :3])
    state = nexts[:, -1]
    reset = torch.ones(B, 1, dtype=torch.bool)
    xt = torch.randn(B, D)
    fresh = module(TensorDict({"x": xt, "first": reset, "m": state}, [B]))
    zero = module(TensorDict({"x": xt}, [B]))
    torch.testing.assert_close(fresh["y"], zero["y"])
    with pytest.raises(KeyError, match="'first'"):  # "is_init" is not its flag
        module(TensorDict({"x": xt, "is_init": reset, "m": state}, [B]))


def test_a_state_without_is_init_raises_naming_init_tracker():
    module = _module()
    x, is_init = _sequence()
    _, nexts = _run_sequential(module, x[:, :2], is_init[:, :2])
    td = TensorDict({"x": torch.randn(B, D), "dnc": nexts[:, -1]}, [B])
    with pytest.raises(KeyError, match="InitTracker"):
        module(td)
    seq = TensorDict({"x": x, "dnc": nexts[:, -1].unsqueeze(1).expand(B, T)}, [B, T])
    with set_recurrent_mode(True), pytest.raises(KeyError, match="is_init"):
        module(seq)


def _where_reset(state, rows):
    """The reference reset: every state tensor zeroed on ``rows`` by ``torch.where``."""
    mask = torch.zeros(B, dtype=torch.bool)
    mask[rows] = True
    return {k: torch.where(mask.view(-1, *([1] * (v.dim() - 1))), 0.0, v) for k, v in state.items()}


def test_a_partial_reset_keeps_the_link_and_memory_whose_reset_rows_are_zero_already():
    """The collector's primer leaves zeros on the rows that start an episode: the reset then
    copies neither the N × N link nor the memory, with the values of torch.where."""
    module = _module()
    x, is_init = _sequence()
    _, nexts = _run_sequential(module, x[:, :3], is_init[:, :3])
    state = {k: v.clone() for k, v in nexts[:, -1].items()}
    assert all(state[k][0].abs().sum() > 0 for k in ("link", "memory"))
    is_init = torch.tensor([True, False, False])
    zeroed = _where_reset(state, [0])
    got = module._reset(zeroed, is_init)
    assert got["link"] is zeroed["link"] and got["memory"] is zeroed["memory"]
    # a state whose reset row is not zero yet is zeroed there, as torch.where does
    got = module._reset(state, is_init)
    for key in MEMORY_STATE_KEYS + CONTROLLER_KEYS:
        assert torch.equal(got[key], zeroed[key]), key
    assert got["link"] is not state["link"] and state["link"][0].abs().sum() > 0


def test_a_partial_reset_of_a_state_with_gradient_gives_torch_wheres_gradient():
    module = _module(detach_memory=False)
    g = torch.Generator().manual_seed(4)
    state = {
        k: torch.randn(B, *s, generator=g, dtype=torch.float64).requires_grad_()
        for k, s in module.state_shapes().items()
    }
    weights = {k: torch.randn(v.shape, generator=g, dtype=torch.float64) for k, v in state.items()}
    is_init = torch.tensor([False, True, False])
    for key in ("link", "memory", "usage", "controller_h"):
        got = module._reset(state, is_init)[key]
        ref = _where_reset(state, [1])[key]
        assert torch.equal(got, ref)
        (g_got,) = torch.autograd.grad((got * weights[key]).sum(), state[key])
        (g_ref,) = torch.autograd.grad((ref * weights[key]).sum(), state[key])
        assert torch.equal(g_got, g_ref) and g_got[1].abs().sum() == 0, key


@pytest.mark.parametrize("recurrent", [False, True])
def test_the_next_state_is_written_beside_entries_already_under_its_prefix(recurrent):
    """The next state goes in as one nested tensordict where there is none yet; where one
    exists, its other entries are kept and the state entries are the same values."""
    module = _module()
    x, is_init = _sequence()
    if not recurrent:
        x, is_init = x[:, 0], is_init[:, 0]
    batch = x.shape[:-1]

    def call(td):
        with set_recurrent_mode(recurrent):
            return module(td)

    fresh = call(TensorDict({"x": x, "is_init": is_init}, batch))
    extra = torch.arange(float(B)).reshape(B, *([1] * (len(batch) - 1))).expand(batch)
    crowded = TensorDict({"x": x, "is_init": is_init, ("next", "dnc", "extra"): extra}, batch)
    crowded = call(crowded)
    assert torch.equal(crowded["next", "dnc", "extra"], extra)
    for name in module.state_names:
        assert torch.equal(crowded["next", "dnc", name], fresh["next", "dnc", name]), name
    assert set(fresh["next", "dnc"].keys()) == set(module.state_names)
