"""Windowed causal transformer: its receptive field, modes, resets, gating, gradients."""

import pytest
import torch
from recurrent_reference import (
    check_slim_windows,
    episode_batch,
    run_episodes_alone,
    run_recurrent,
    run_sequential,
)
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from memnav_rl.modules import WindowTransformerModule, make_policy
from memnav_rl.modules.transformer import GATE_BIAS, GRUGate, layer_memories

K = 4  # a short window, so that the tests cross it


def _policy(**kw):
    torch.manual_seed(0)
    return make_policy("transformer", hidden=16, **{"context": K, "num_heads": 2, **kw})


def _module(**kw):
    torch.manual_seed(0)
    args = {"context": K, "num_heads": 2, "in_key": "x", "out_key": "y", **kw}
    return WindowTransformerModule(8, **args).double()


def _inputs(steps, resets=(), seed=0, batch=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, steps, 8, generator=g, dtype=torch.float64)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    for t in resets:
        is_init[:, t] = True
    return x, is_init


def _recurrent(module, x, is_init):
    td = TensorDict({"x": x, "is_init": is_init}, x.shape[:2])
    with set_recurrent_mode(True), torch.no_grad():
        return module(td)["y"]


# --- receptive field -------------------------------------------------------------------------


@pytest.mark.parametrize("gated", [True, False])
def test_output_ignores_steps_before_the_last_reset_and_beyond_k_steps_back(gated):
    module = _module(gated=gated)
    steps, reset = 14, 9
    x, is_init = _inputs(steps, resets=[reset])
    base = _recurrent(module, x, is_init)
    # a random push (a constant one would vanish in the LayerNorms)
    push = 3.0 * torch.randn(8, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    for s in range(steps):
        moved = x.clone()
        moved[:, s] += push
        out = _recurrent(module, moved, is_init)
        for t in range(steps):
            episode_start = reset if t >= reset else 0
            inside = episode_start <= s <= t and t - s < K
            changed = bool((out[:, t] - base[:, t]).abs().max() > 1e-9)
            if inside:
                assert changed, (s, t)
            else:
                assert torch.equal(out[:, t], base[:, t]), (s, t)


def test_band_layers_equal_a_naive_loop_over_each_steps_own_keys():
    """Independent of the masks and the stored memories: each episode alone, each layer
    query by query over its own band x_{max(start, p−m_l)..p}, distances p − j."""
    module = _module()
    x, is_init = _inputs(9, resets=[6], seed=1)
    out = _recurrent(module, x, is_init)
    assert module.memories == (1, 2)
    with torch.no_grad():
        for begin, end in ((0, 6), (6, 9)):
            stream = x[:, begin:end]
            for m, block in zip(module.memories, module.blocks):
                rows = []
                for p in range(stream.shape[1]):
                    lo = max(0, p - m)
                    n = p - lo + 1
                    distance = torch.arange(n - 1, -1, -1)[None]
                    allowed = torch.ones(1, 1, n, dtype=torch.bool)
                    rows.append(block(stream[:, p : p + 1], stream[:, lo : p + 1], allowed, distance))
                stream = torch.cat(rows, 1)
            torch.testing.assert_close(
                out[:, begin:end], module.norm_out(stream), atol=1e-12, rtol=1e-12
            )


def test_next_state_holds_each_layers_last_inputs_and_their_validity():
    module = _module()
    x, is_init = _inputs(6, resets=[4], seed=2)
    td = TensorDict({"x": x, "is_init": is_init}, [1, 6])
    with set_recurrent_mode(True), torch.no_grad():
        out = module(td)
    state = out["next", "transformer"][0]
    # valid: the K − 1 = 3 steps up to t; the episode began at 4
    assert state["valid"][5].tolist() == [0.0, 1.0, 1.0]
    assert state["valid"][4].tolist() == [0.0, 0.0, 1.0]
    assert state["valid"][3].tolist() == [1.0, 1.0, 1.0]
    torch.testing.assert_close(state["memory_0"][:, 0], x[0])  # layer 0 keeps x_t
    # layer 1 keeps its inputs at t − 1, t: the window slides by one step, across the
    # reset too (step 3's entry stays at step 4, marked invalid, and is never read)
    for t in range(1, 6):
        torch.testing.assert_close(state["memory_1"][t, 0], state["memory_1"][t - 1, 1])


def test_layer_memories_split_the_context_and_refuse_a_short_one():
    assert layer_memories(32, 2) == (15, 16) and layer_memories(5, 4) == (1, 1, 1, 1)
    assert sum(layer_memories(128, 3)) == 127
    with pytest.raises(ValueError, match="context must exceed num_layers"):
        layer_memories(2, 2)


# --- modes, resets, different episode ends -------------------------------------------------


def test_sequential_equals_recurrent_with_a_mid_window_reset_and_a_carried_state():
    policy = _policy()
    _, states = run_sequential(policy, episode_batch([[0]] * 3, 6, seed=3))
    start = states[:, -1]  # a full window carried in
    data = episode_batch([[3], [], [1, 5]], 7, seed=4)  # T = 7 > K: the window slides
    seq, seq_next = run_sequential(policy, data, start)
    rec = run_recurrent(policy, data, start)
    torch.testing.assert_close(rec["features"], seq["features"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rec["logits"], seq["logits"], atol=1e-5, rtol=1e-5)
    for key in policy.state_keys:
        torch.testing.assert_close(rec.get(("next", *key)), seq_next[key], atol=1e-5, rtol=1e-5)
    # the row without a reset really used the carried window: a zero start differs
    fresh = run_recurrent(policy, data)
    assert (fresh["features"][1, 0] - rec["features"][1, 0]).abs().max() > 1e-4
    # only the first step's stored window is read
    td = data.select("observation", "is_init").clone()
    td.update(start.unsqueeze(1).expand(3, 7).clone())
    td["transformer", "memory_0"][:, 1:] = 1e3
    td["transformer", "memory_1"][:, 1:] = 1e3
    with set_recurrent_mode(True):
        again = policy(td)
    torch.testing.assert_close(again["features"], rec["features"])


def test_episodes_ending_at_different_times_match_each_episode_run_alone():
    policy = _policy()
    data = episode_batch([[0, 3], [0, 6, 7], [0], [0, 1, 2, 8]], 10, seed=5)
    alone = run_episodes_alone(policy, data)
    seq, _ = run_sequential(policy, data)
    rec = run_recurrent(policy, data)
    torch.testing.assert_close(seq["features"], alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rec["features"], alone, atol=1e-5, rtol=1e-5)


def test_invalid_entries_of_a_stored_memory_are_never_read():
    policy = _policy()
    data = episode_batch([[], []], 3, seed=6)
    _, states = run_sequential(policy, episode_batch([[0], [0]], 1, seed=7))
    start = states[:, -1]  # one step of the episode so far
    assert start["transformer", "valid"][0].tolist() == [0.0, 0.0, 1.0]
    poisoned = start.clone()
    poisoned["transformer", "memory_1"][:, 0] = 1e6
    a, b = run_recurrent(policy, data, start), run_recurrent(policy, data, poisoned)
    torch.testing.assert_close(a["features"], b["features"])


# --- gating -------------------------------------------------------------------------------


def test_gru_gate_follows_gtrxl_and_starts_near_the_identity():
    torch.manual_seed(0)
    gate = GRUGate(5).double()
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(2, 3, 5, generator=g, dtype=torch.float64).unbind(0)
    w_r, w_z, w_g = gate.from_y.weight.chunk(3, 0)
    u_rz, b_rz = gate.from_x.weight, gate.from_x.bias
    u_r, u_z = u_rz.chunk(2, 0)
    b_r, b_z = b_rz.chunk(2, 0)
    r = torch.sigmoid(y @ w_r.T + x @ u_r.T + b_r)
    z = torch.sigmoid(y @ w_z.T + x @ u_z.T + b_z - GATE_BIAS)
    h = torch.tanh(y @ w_g.T + (r * x) @ gate.candidate_x.weight.T)
    torch.testing.assert_close(gate(x, y), (1 - z) * x + z * h, atol=1e-12, rtol=1e-12)
    # with zero weights z = σ(−b_g): the gate passes 88 % of the stream
    with torch.no_grad():
        for p in gate.parameters():
            p.zero_()
    torch.testing.assert_close(gate(x, torch.zeros_like(x)), x * (1 - torch.sigmoid(torch.tensor(-GATE_BIAS))).item())


# --- gradients ----------------------------------------------------------------------------


def test_gradients_reach_only_the_expected_parameters():
    policy = _policy()
    _, states = run_sequential(policy, episode_batch([[0]] * 2, 5, seed=8))
    start = states[:, -1].apply(lambda v: v.detach().clone().requires_grad_())
    data = episode_batch([[2], [2]], 5, seed=9)  # every row resets at step 2
    block = "module.0.module.1.blocks.{}.attention."

    def grads(step, on="logits"):
        policy.zero_grad(set_to_none=True)
        for v in start.values(True, True):
            v.grad = None
        out = run_recurrent(policy, data, start)
        out[on][:, step].sum().backward()
        memory = [start["transformer", f"memory_{i}"].grad for i in range(2)]
        return {n: p.grad for n, p in policy.named_parameters()}, memory

    def nonzero(g):
        return g is not None and bool(g.abs().sum() > 0)

    # at the reset step each query sees only itself: the attention weight is 1 whatever the
    # queries, keys and position biases, so W_q, W_k and the biases get no gradient
    g, memory = grads(2)
    d = 16
    for i in range(2):
        assert not nonzero(g[block.format(i) + "query.weight"])
        assert not nonzero(g[block.format(i) + "key_value.weight"][:d])
        assert nonzero(g[block.format(i) + "key_value.weight"][d:])  # the values
        assert not nonzero(g[block.format(i) + "relative_bias"])
    assert not any(nonzero(m) for m in memory), "the carried memory must not matter after a reset"
    # one step later (steps 2, 3 valid): the top layer's distance 2 (step 1) is never used
    g, _ = grads(3)
    top, bottom = g[block.format(1) + "relative_bias"], g[block.format(0) + "relative_bias"]
    assert nonzero(top[:, :2]) and not nonzero(top[:, 2]) and nonzero(bottom)
    assert nonzero(g[block.format(1) + "query.weight"])
    # two steps later all three distances are
    g, _ = grads(4)
    assert all(nonzero(g[block.format(1) + "relative_bias"][:, k]) for k in range(3))
    # before the reset the carried memories are read
    _, memory = grads(1)
    assert all(nonzero(m) for m in memory)
    # a loss on the features never reaches the readout; it reaches everything else
    g, _ = grads(4, on="features")
    readout = [n for n in g if n.startswith("module.0.module.3.")]
    assert readout and not any(nonzero(g[n]) for n in readout)
    assert all(nonzero(g[n]) for n in g if n not in readout)


# --- TorchRL plumbing ------------------------------------------------------------------------


def test_checkpoint_round_trip_rebuilds_the_same_policy(tmp_path):
    from memnav_rl.trainers.checkpoint import load_policy, save_checkpoint

    policy = _policy(gated=False, num_layers=1)
    path = save_checkpoint(tmp_path / "tr.pt", policy, None, {"model": policy.config}, {"frames": 0})
    loaded, config = load_policy(path)
    assert config["model"]["context"] == K and config["model"]["gated"] is False
    data = episode_batch([[0, 2], [0]], 6, seed=10)
    torch.testing.assert_close(run_recurrent(loaded, data)["logits"], run_recurrent(policy, data)["logits"])


def test_bad_arguments_raise_naming_them():
    with pytest.raises(ValueError, match="context"):
        make_policy("transformer", context=0)
    with pytest.raises(ValueError, match="context must exceed num_layers"):
        make_policy("transformer", context=3, num_layers=3)
    with pytest.raises(ValueError, match="num_heads"):
        make_policy("transformer", num_heads=5)
    with pytest.raises(TypeError, match="gated"):
        make_policy("transformer", gated=1)
    with pytest.raises(ValueError, match="state_size"):
        make_policy("transformer", state_size=8)
    policy = _policy()
    td = TensorDict({"observation": torch.zeros(2, 145), "is_init": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    td["transformer", "memory_0"] = torch.zeros(2, K + 1, 16)
    with pytest.raises(ValueError, match="shape"):
        policy(td)


def test_slim_windows_give_the_loss_and_gradients_of_the_full_ones():
    check_slim_windows("transformer", {"context": 6})
