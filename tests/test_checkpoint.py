"""Tests for memnav_rl.trainers.checkpoint (save / load / restore / load_policy)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl.modules import make_policy
from memnav_rl.trainers.checkpoint import (
    CHECKPOINT_FORMAT,
    load_checkpoint,
    load_policy,
    restore_checkpoint,
    save_checkpoint,
)


def _trained(arch: str, steps: int = 3, **kw):
    torch.manual_seed(0)
    policy = make_policy(arch, hidden=16, **kw)
    opt = torch.optim.RMSprop(policy.parameters(), lr=1e-2)
    for _ in range(steps):
        obs = torch.randn(4, 145)
        td = policy(TensorDict({"observation": obs, "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4]))
        loss = td["logits"].logsumexp(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy, opt


def test_round_trip_restores_weights_optimizer_config_counters(tmp_path):
    policy, opt = _trained("ff")
    config = {"model": dict(policy.config), "optim": {"name": "rmsprop", "lr": 1e-2}}
    path = save_checkpoint(tmp_path / "sub" / "last.pt", policy, opt, config, {"frames": 120, "updates": 3})
    # readable with the safe loader alone
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT
    fresh = make_policy("ff", hidden=16)
    fresh_opt = torch.optim.RMSprop(fresh.parameters(), lr=1e-2)
    ckpt = restore_checkpoint(path, fresh, fresh_opt, arch="ff")
    assert ckpt["counters"] == {"frames": 120, "updates": 3}
    assert ckpt["config"] == config
    for (k, a), (_, b) in zip(policy.state_dict().items(), fresh.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)
    # RMSProp's running averages continue: one more identical step gives identical weights
    for p, q in zip(opt.state_dict()["state"].values(), fresh_opt.state_dict()["state"].values()):
        torch.testing.assert_close(p["square_avg"], q["square_avg"])
        assert p["step"] == q["step"]
    x = torch.randn(4, 145)
    for pol, o in ((policy, opt), (fresh, fresh_opt)):
        loss = pol(TensorDict({"observation": x}, [4]))["logits"].pow(2).mean()
        o.zero_grad()
        loss.backward()
        o.step()
    for a, b in zip(policy.parameters(), fresh.parameters()):
        torch.testing.assert_close(a, b)


def test_load_policy_rebuilds_a_recurrent_policy_that_acts_identically(tmp_path):
    policy, opt = _trained("dnc_reg", memory_size=8, word_size=4)
    path = save_checkpoint(tmp_path / "best.pt", policy, opt, {"model": policy.config}, {"frames": 1})
    rebuilt, config = load_policy(path)
    assert config["model"]["arch"] == "dnc_reg" and rebuilt.arch == "dnc_reg"
    assert not rebuilt.training
    policy.eval()
    td = TensorDict({"observation": torch.randn(3, 145), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    for key, spec in policy.make_tensordict_primer().primers.items(True, True):
        td.set(key, spec.zero((3,)))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a = policy(td.clone())
        b = rebuilt(td.clone())
    torch.testing.assert_close(a["logits"], b["logits"])


def test_corrupt_truncated_and_foreign_files_give_clear_errors(tmp_path):
    policy, opt = _trained("ff", steps=1)
    good = save_checkpoint(tmp_path / "good.pt", policy, opt, {"model": policy.config}, {})
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="could not be read"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="could not be read"):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save(policy.state_dict(), foreign)  # a bare state_dict, not our format
    with pytest.raises(ValueError, match="not a memnav_rl checkpoint"):
        load_checkpoint(foreign)
    incomplete = tmp_path / "incomplete.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "version": 1, "model": {}}, incomplete)
    with pytest.raises(ValueError, match=r"lacks the entries \['optimizer', 'config', 'counters'\]"):
        load_checkpoint(incomplete)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_mismatched_checkpoints_name_the_mismatch(tmp_path):
    policy, opt = _trained("lstm")
    path = save_checkpoint(tmp_path / "lstm.pt", policy, opt, {"model": policy.config}, {})
    with pytest.raises(ValueError, match=r"model\.arch='lstm', but arch='dnc_reg'"):
        restore_checkpoint(path, make_policy("dnc_reg", hidden=16), arch="dnc_reg")
    with pytest.raises(ValueError, match="missing keys"):
        restore_checkpoint(path, make_policy("dnc", hidden=16))
    with pytest.raises(ValueError, match="shape mismatches"):
        restore_checkpoint(path, make_policy("lstm", hidden=32))
    other = make_policy("lstm", hidden=16)
    partial = torch.optim.RMSprop([next(other.parameters())])
    with pytest.raises(ValueError, match=r"parameter groups of sizes \[\d+\], the optimizer given has \[1\]"):
        restore_checkpoint(path, other, partial)
    no_arch = save_checkpoint(tmp_path / "noarch.pt", policy, None, {"optim": {}}, {})
    with pytest.raises(ValueError, match=r"no config\['model'\]\['arch'\]"):
        load_policy(no_arch)
    with pytest.raises(ValueError, match="holds no optimizer state"):
        restore_checkpoint(no_arch, policy, opt)


def test_save_rejects_unsafe_config_values(tmp_path):
    policy = make_policy("ff", hidden=8)
    with pytest.raises(TypeError, match=r"config\.model\.fn holds a builtin_function_or_method"):
        save_checkpoint(tmp_path / "x.pt", policy, None, {"model": {"fn": len}}, {})
    assert not (tmp_path / "x.pt").exists()


class _Foreign:
    """A Python object: the safe loader refuses files that pickle one."""


def test_a_file_with_python_objects_is_not_a_checkpoint_and_no_unsafe_advice_is_relayed(tmp_path):
    path = tmp_path / "pickled.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "model": _Foreign()}, path)
    with pytest.raises(ValueError) as info:
        load_checkpoint(path)
    assert str(info.value) == f"checkpoint {str(path)!r} is not a memnav_rl checkpoint"
    # nothing of torch's message (which suggests weights_only=False) travels with it
    assert info.value.__cause__ is None and info.value.__suppress_context__
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError) as info:
        load_checkpoint(garbage)
    assert "weights_only" not in str(info.value) and "could not be read" in str(info.value)


def test_non_finite_weights_or_optimizer_state_are_refused_by_name(tmp_path):
    policy, opt = _trained("lstm")
    state = policy.state_dict()
    name = next(k for k in state if state[k].is_floating_point() and state[k].numel() > 3)
    with torch.no_grad():
        state[name].view(-1)[[1, 3]] = torch.tensor([float("nan"), float("inf")])
    path = save_checkpoint(tmp_path / "nan.pt", policy, opt, {"model": policy.config}, {})
    with pytest.raises(ValueError, match=rf"non-finite values in model tensor '{name}' \(1 NaN and 1 inf"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match=name):
        load_policy(path)
    fine, opt = _trained("ff")
    first = next(iter(opt.state))
    opt.state[first]["square_avg"].view(-1)[0] = float("inf")
    path = save_checkpoint(tmp_path / "inf.pt", fine, opt, {"model": fine.config}, {})
    with pytest.raises(ValueError, match=r"optimizer state 'square_avg' of parameter 0 \(0 NaN and 1 inf"):
        restore_checkpoint(path, make_policy("ff", hidden=16))


def test_another_kind_of_optimizer_is_refused_before_anything_changes(tmp_path):
    policy, _ = _trained("ff")
    adam = torch.optim.Adam(policy.parameters(), lr=1e-3)
    policy(TensorDict({"observation": torch.randn(2, 145)}, [2]))["logits"].sum().backward()
    adam.step()
    path = save_checkpoint(tmp_path / "adam.pt", policy, adam, {"model": policy.config}, {})
    fresh = make_policy("ff", hidden=16)
    before = {k: v.clone() for k, v in fresh.state_dict().items()}
    rms = torch.optim.RMSprop(fresh.parameters(), lr=1e-3)
    with pytest.raises(ValueError, match="holds the state of the optimizer Adam, but the optimizer given is RMSprop"):
        restore_checkpoint(path, fresh, rms)
    assert rms.state_dict()["state"] == {}
    for k, v in fresh.state_dict().items():
        torch.testing.assert_close(v, before[k])  # the weights were not loaded either
    # a file written before the class was stored: the hyperparameter names tell the kind
    old = torch.load(path, weights_only=True)
    del old["optimizer_class"]
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ValueError, match=r"hyperparameters .*'betas'.* it was saved by another kind"):
        restore_checkpoint(tmp_path / "old.pt", fresh, rms)
    restore_checkpoint(tmp_path / "old.pt", fresh, torch.optim.Adam(fresh.parameters(), lr=1e-3))


def test_a_changed_learning_rate_is_applied_and_reported(tmp_path):
    policy, opt = _trained("ff")  # RMSprop, lr 1e-2
    path = save_checkpoint(tmp_path / "c.pt", policy, opt, {"model": policy.config}, {})
    fresh = make_policy("ff", hidden=16)
    new = torch.optim.RMSprop(fresh.parameters(), lr=5e-3)
    ckpt = restore_checkpoint(path, fresh, new)
    assert new.param_groups[0]["lr"] == 5e-3
    assert ckpt["optimizer_changes"] == [{"group": 0, "key": "lr", "checkpoint": 1e-2, "applied": 5e-3}]
    # the running state did come from the checkpoint
    for p, q in zip(opt.state_dict()["state"].values(), new.state_dict()["state"].values()):
        torch.testing.assert_close(p["square_avg"], q["square_avg"])
    same = torch.optim.RMSprop(make_policy("ff", hidden=16).parameters(), lr=1e-2)
    assert restore_checkpoint(path, make_policy("ff", hidden=16), same)["optimizer_changes"] == []
