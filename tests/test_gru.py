"""GRU policy: torch's GRU cell by hand, modes, resets, different episode ends, gradients."""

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
from torchrl.modules import GRUModule, set_recurrent_mode

from memnav_rl.modules import GRUCore, make_policy


def _policy(**kw):
    torch.manual_seed(0)
    return make_policy("gru", hidden=16, **kw)


def test_features_are_the_gru_cell_on_the_second_fc_layer():
    """h_t = GRUCell(fc2(obs_t), h_{t−1}) with the module's weights, zeroed at is_init."""
    policy = _policy()
    fc, core = policy.module[0].module[0], policy.module[0].module[1]
    cell = torch.nn.GRUCell(16, 16)
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(cell, name).copy_(getattr(core.gru, f"{name}_l0"))
    data = episode_batch([[0, 3], [0], [0, 1]], 5, seed=1)
    out, _ = run_sequential(policy, data)
    h = torch.zeros(3, 16)
    with torch.no_grad():
        for t in range(5):
            h = torch.where(data["is_init"][:, t], 0.0, h)
            h = cell(fc.module(data["observation"][:, t]), h)
            torch.testing.assert_close(out["features"][:, t], h, atol=1e-6, rtol=1e-6)


def test_sequential_equals_recurrent_with_a_mid_window_reset_and_a_carried_state():
    policy = _policy()
    _, states = run_sequential(policy, episode_batch([[0]] * 3, 4, seed=2))
    start = states[:, -1]
    data = episode_batch([[2], [], [1, 4]], 6, seed=3)
    seq, seq_next = run_sequential(policy, data, start)
    # what a collector stores: the carried state at steps 0.., zeros at episode starts
    td = data.select("observation", "is_init").clone()
    stored = torch.cat([start["recurrent_state"].unsqueeze(1), seq_next[:, :-1]["recurrent_state"]], 1)
    td["recurrent_state"] = torch.where(data["is_init"][..., None], 0.0, stored)
    with set_recurrent_mode(True):
        rec = policy(td)
    torch.testing.assert_close(rec["features"], seq["features"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rec["logits"], seq["logits"], atol=1e-5, rtol=1e-5)
    fresh = run_recurrent(policy, data)
    assert (fresh["features"][1, 0] - rec["features"][1, 0]).abs().max() > 1e-4


def test_episodes_ending_at_different_times_match_each_episode_run_alone():
    policy = _policy()
    data = episode_batch([[0, 3], [0, 5, 6], [0], [0, 1, 2, 7]], 9, seed=4)
    alone = run_episodes_alone(policy, data)
    seq, _ = run_sequential(policy, data)
    rec = run_recurrent(policy, data)
    torch.testing.assert_close(seq["features"], alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rec["features"], alone, atol=1e-5, rtol=1e-5)


def test_gradients_reach_only_the_expected_parameters():
    policy = _policy()
    data = episode_batch([[0], [0]], 3, seed=5)

    def grads(step, on="logits"):
        policy.zero_grad(set_to_none=True)
        out = run_recurrent(policy, data)
        out[on][:, step].sum().backward()
        return {n: p.grad for n, p in policy.named_parameters()}

    def nonzero(g):
        return g is not None and bool(g.abs().sum() > 0)

    # at the episode's first step h_{t−1} = 0: W_hh multiplies zero and gets no gradient
    g = grads(0)
    core = "module.0.module.1.gru."
    assert not nonzero(g[core + "weight_hh_l0"])
    assert all(nonzero(g[core + n]) for n in ("weight_ih_l0", "bias_ih_l0", "bias_hh_l0"))
    g = grads(2)
    assert nonzero(g[core + "weight_hh_l0"])
    g = grads(2, on="features")
    readout = [n for n in g if n.startswith("module.0.module.2.")]
    assert readout and not any(nonzero(g[n]) for n in readout)
    assert all(nonzero(g[n]) for n in g if n not in readout)


def test_state_checks_renamed_flag_and_primer_dtype():
    policy = _policy()
    td = TensorDict({"observation": torch.zeros(2, 145), "is_init": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    td["recurrent_state"] = torch.zeros(2, 16)
    with pytest.raises(ValueError, match="recurrent_state"):
        policy(td)
    td["recurrent_state"] = torch.zeros(2, 1, 16)
    with pytest.raises(KeyError, match="InitTracker"):
        policy(td.exclude("is_init"))
    # the flag is read from is_init_key: a reset there zeroes a non-zero state
    core = GRUCore(4, 3, in_key="x", out_key="y", is_init_key="first")
    assert isinstance(core, GRUModule)
    x, h = torch.randn(2, 4), torch.randn(2, 1, 3)
    reset = core(TensorDict({"x": x, "first": torch.ones(2, 1, dtype=torch.bool), "recurrent_state": h}, [2]))
    bare = core(TensorDict({"x": x}, [2]))
    kept = core(TensorDict({"x": x, "first": torch.zeros(2, 1, dtype=torch.bool), "recurrent_state": h}, [2]))
    torch.testing.assert_close(reset["y"], bare["y"])
    assert (kept["y"] - reset["y"]).abs().max() > 1e-4
    assert "is_init" not in reset.keys()
    primer = _policy().to(torch.float64).make_tensordict_primer()
    assert primer.primers["recurrent_state"].dtype == torch.float64


def test_checkpoint_round_trip_rebuilds_the_same_policy(tmp_path):
    from memnav_rl.trainers.checkpoint import load_policy, save_checkpoint

    policy = _policy(state_key="g")
    path = save_checkpoint(tmp_path / "gru.pt", policy, None, {"model": policy.config}, {"frames": 0})
    loaded, config = load_policy(path)
    assert config["model"]["arch"] == "gru" and loaded.state_keys == [("g", "recurrent_state")]
    data = episode_batch([[0, 2], [0]], 4, seed=6)
    torch.testing.assert_close(run_recurrent(loaded, data)["logits"], run_recurrent(policy, data)["logits"])


def test_slim_windows_give_the_loss_and_gradients_of_the_full_ones():
    check_slim_windows("gru", {})
