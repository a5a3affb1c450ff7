"""recipes/utils.py: the L2 group and decoupled weight decay of the DAgger recipe."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import utils

from memnav_rl.modules import make_policy


def test_l2_groups_name_the_memory_parameters():
    reg = make_policy("dnc_reg", hidden=16, memory_size=8, word_size=4)
    assert [id(p) for p in utils.l2_group(reg)] == [id(p) for p in reg.regularized_parameters()]
    lstm = make_policy("lstm", hidden=16)
    assert utils.l2_group(lstm) == []
    group = utils.l2_group(lstm, "lstm")
    assert sum(p.numel() for p in group) == 4 * 16 * (16 + 16 + 2)  # W_ih, W_hh, two biases
    with pytest.raises(ValueError, match="has no LSTM layer"):
        utils.l2_group(make_policy("ff", hidden=8), "lstm")
    with pytest.raises(ValueError, match="must be 'auto' or 'lstm', got 'all'"):
        utils.l2_group(lstm, "all")


def test_decoupled_weight_decay_shrinks_only_the_group():
    """With zero gradients Adam moves nothing, so one AdamW step is θ ← (1 − lr·λ)·θ on the
    group and leaves every other parameter where it was."""
    policy = make_policy("lstm", hidden=8)
    group = utils.l2_group(policy, "lstm")
    opt = utils.make_optimizer(policy, {"name": "adam", "lr": 0.01}, decay_params=group, weight_decay=0.5)
    before = {id(p): p.detach().clone() for p in policy.parameters()}
    for p in policy.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    ids = {id(p) for p in group}
    for p in policy.parameters():
        expected = before[id(p)] * (1 - 0.01 * 0.5) if id(p) in ids else before[id(p)]
        torch.testing.assert_close(p.detach(), expected, atol=1e-7, rtol=0)
    with pytest.raises(ValueError, match=r"needs optim\.name=adam, got 'rmsprop'"):
        utils.make_optimizer(policy, {"name": "rmsprop"}, decay_params=group, weight_decay=0.1)
