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
    adam = torch.optim.Adam([next(other.parameters())])
    with pytest.raises(ValueError, match=r"parameter groups of sizes \[\d+\], the optimizer given has \[1\]"):
        restore_checkpoint(path, other, adam)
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
