"""rescale_features: the rescaled policy's logits equal the original's on the same episodes,
its features are exactly scaled, and the archs without a Linear + ReLU feature layer refuse."""

import numpy as np
import pytest
import torch

from memnav_rl.evaluation import collect_vc_dataset, estimate_vc
from memnav_rl.evaluation.generalization import feature_layers, rescale_features
from memnav_rl.modules import make_policy


@pytest.mark.parametrize("arch", ["ff", "dnc_reg"])
def test_rescaled_policy_acts_the_same_and_its_features_scale(arch):
    torch.manual_seed(1)
    policy = make_policy(arch)
    per_unit = torch.exp(torch.linspace(-2.0, 2.0, 128, dtype=torch.float64))
    base = collect_vc_dataset(policy, episodes=3, seed=2)
    for scale, factor in ((10.0, torch.full((128,), 10.0)), (per_unit, per_unit.float())):
        twin = collect_vc_dataset(rescale_features(policy, scale), episodes=3, seed=2)
        # same states (the expert drives), same logits up to float rounding
        assert torch.equal(twin.observations, base.observations)
        torch.testing.assert_close(twin.logits, base.logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(twin.features, base.features * factor, rtol=1e-5, atol=1e-6)
    # the original is untouched
    again = collect_vc_dataset(policy, episodes=3, seed=2)
    assert torch.equal(again.features, base.features)


def test_the_papers_eta_moves_under_the_rescaling_and_the_radius_with_it():
    torch.manual_seed(0)
    policy = make_policy("ff")
    data = collect_vc_dataset(policy, episodes=4, seed=0)
    big = collect_vc_dataset(rescale_features(policy, 10.0), episodes=4, seed=0)
    a, b = estimate_vc(data.features, data.actions), estimate_vc(big.features, big.actions)
    assert b.radius == pytest.approx(10 * a.radius, rel=1e-5)
    assert np.mean([c.eta for c in b.classes]) > 2 * np.mean([c.eta for c in a.classes])
    na = estimate_vc(data.features, data.actions, normalize="radius")
    nb = estimate_vc(big.features, big.actions, normalize="radius")
    np.testing.assert_allclose([c.eta for c in nb.classes], [c.eta for c in na.classes], rtol=1e-4)


@pytest.mark.parametrize("arch", ["lstm", "gru"])
def test_bounded_recurrent_features_have_no_rescaling(arch):
    upstream, readout = feature_layers(make_policy(arch))
    assert upstream is None and readout.out_features == 4
    with pytest.raises(ValueError, match="not the output of a Linear \\+ ReLU"):
        rescale_features(make_policy(arch), 2.0)


def test_bad_scales_are_named():
    policy = make_policy("ff")
    with pytest.raises(ValueError, match="> 0"):
        rescale_features(policy, -1.0)
    with pytest.raises(ValueError, match="shape"):
        rescale_features(policy, torch.ones(3))
    with pytest.raises(ValueError, match="linear readout"):
        feature_layers(torch.nn.Linear(2, 2))


def test_a_renamed_features_key_is_followed():
    from tensordict import TensorDict

    policy = make_policy("ff", features_key="psi")
    upstream, readout = feature_layers(policy)
    assert upstream.out_features == 128 and readout.out_features == 4
    td = TensorDict({"observation": torch.randn(5, 145, generator=torch.Generator().manual_seed(1))}, [5])
    a, b = policy(td.clone()), rescale_features(policy, 3.0)(td.clone())
    torch.testing.assert_close(b["psi"], 3.0 * a["psi"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b["logits"], a["logits"], rtol=1e-5, atol=1e-5)


def test_the_readout_is_the_linear_that_reads_the_features_and_a_writer_is_required():
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torch import nn

    body = TensorDictModule(nn.Sequential(nn.Linear(3, 5), nn.ReLU()), ["observation"], ["features"])
    readout = TensorDictModule(nn.Linear(5, 2), ["features"], ["logits"])
    after = TensorDictModule(nn.Linear(2, 2), ["logits"], ["other"])  # a Linear, not the readout
    up, out = feature_layers(TensorDictSequential(body, readout, after))
    assert up is body.module[0] and out is readout.module
    with pytest.raises(ValueError, match="must write"):
        feature_layers(TensorDictSequential(readout))  # a readout, but nothing writes the features


def test_a_zero_scale_is_refused():
    with pytest.raises(ValueError, match="> 0"):
        rescale_features(make_policy("ff"), 0.0)


def test_a_nested_features_key_read_back_from_a_checkpoint_as_a_list_is_followed(tmp_path):
    from memnav_rl.trainers import load_policy
    from memnav_rl.trainers.checkpoint import save_checkpoint

    net = make_policy("ff", features_key=("out", "psi"))
    path = save_checkpoint(tmp_path / "p.pt", net, None, {"model": dict(net.config)}, {"frames": 0})
    policy, config = load_policy(path)
    assert config["model"]["features_key"] == ["out", "psi"]  # what a checkpoint keeps
    upstream, readout = feature_layers(policy)
    assert upstream.out_features == 128 and readout.in_features == 128
