"""memnav_rl.modules._recurrent_core: the frame shared by the transformer and LRU cores,
checked on a toy core whose answer is known in closed form (a running sum with resets)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from memnav_rl.modules._recurrent_core import _RecurrentCore


class _RunningSum(_RecurrentCore):
    """y_t = s_t = s_{t-1}·(1 − is_init_t) + x_t, a state of one vector ``"total"``."""

    def __init__(self, size: int = 3, **keys) -> None:
        super().__init__(size, size, ("total",), in_key="x", out_key="y", state_key="sum", **keys)
        self.scale = torch.nn.Parameter(torch.ones(()))  # gives the state its dtype

    def state_shapes(self):
        return {"total": (self.input_size,)}

    def _scan(self, x, is_init, state):
        total, out = state["total"], []
        for t in range(x.shape[1]):
            total = total * (~is_init[:, t, None]) + self.scale * x[:, t]
            out.append(total)
        y = torch.stack(out, 1)
        return y, {"total": y}


def _hand_sum(x: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
    """The same running sum, one python loop per row, from zero."""
    out = torch.zeros_like(x)
    for b in range(x.shape[0]):
        acc = torch.zeros(x.shape[-1], dtype=x.dtype)
        for t in range(x.shape[1]):
            acc = (0 if bool(is_init[b, t]) else acc) + x[b, t]
            out[b, t] = acc
    return out


def test_recurrent_and_sequential_modes_give_the_hand_computed_running_sum():
    core = _RunningSum().double()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    is_init = torch.zeros(2, 6, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True  # a reset inside the window
    expected = _hand_sum(x, is_init[..., 0])
    with set_recurrent_mode(True):
        out = core(TensorDict(x=x, is_init=is_init, batch_size=[2, 6]))
    torch.testing.assert_close(out["y"], expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(out["next", "sum", "total"], expected, rtol=0, atol=1e-12)
    # one step per call, the state carried by hand as a collector does
    state = None
    for t in range(6):
        td = TensorDict(x=x[:, t], is_init=is_init[:, t], batch_size=[2])
        if state is not None:
            td["sum", "total"] = state
        td = core(td)
        torch.testing.assert_close(td["y"], expected[:, t], rtol=0, atol=1e-12)
        state = td["next", "sum", "total"]


def test_recurrent_mode_reads_only_the_first_steps_state():
    core = _RunningSum(2)
    x = torch.ones(1, 3, 2)
    stored = torch.tensor([[[10.0, 10.0], [-99.0, -99.0], [-99.0, -99.0]]])
    td = TensorDict(x=x, is_init=torch.zeros(1, 3, 1, dtype=torch.bool), batch_size=[1, 3])
    td["sum", "total"] = stored
    with set_recurrent_mode(True):
        out = core(td)
    assert out["y"][0, :, 0].tolist() == [11.0, 12.0, 13.0]


def test_a_state_without_is_init_wrong_shapes_and_clashing_keys_are_refused():
    core = _RunningSum(2)
    td = TensorDict(x=torch.ones(4, 2), batch_size=[4])
    assert core(td.clone())["y"].tolist() == [[1.0, 1.0]] * 4  # no state, no flag: zeros
    td["sum", "total"] = torch.zeros(4, 2)
    with pytest.raises(KeyError, match="InitTracker"):
        core(td.clone())
    td["is_init"] = torch.zeros(4, 1, dtype=torch.bool)
    td["sum", "total"] = torch.zeros(4, 3)
    with pytest.raises(ValueError, match=r"state \('sum', 'total'\) has shape \(4, 3\), expected \(4, 2\)"):
        core(td)
    with pytest.raises(ValueError, match="must all differ"):
        _RecurrentCore(2, 2, ("h",), in_key="x", out_key="x", state_key="s")
    with pytest.raises(ValueError, match="must all differ"):
        _RecurrentCore(2, 2, ("h",), in_key=("s", "x"), out_key="y", state_key="s")


def test_the_primer_follows_the_parameters_dtype():
    primer = _RunningSum(3).double().make_tensordict_primer()
    spec = primer.primers["sum", "total"]
    assert spec.shape == torch.Size([3]) and spec.dtype == torch.float64


def test_every_policy_core_follows_the_protocol_its_policy_and_primer_agree():
    """Each arch's core lists the policy's state keys, with the primer's shapes and dtype
    and the flag the window-state packing reads (window start only, or every start)."""
    from memnav_rl.modules import ARCHS, make_policy
    from memnav_rl.modules._recurrent_core import _CoreProtocol

    small = {"dnc": {"memory_size": 6, "word_size": 4}, "dnc_reg": {"memory_size": 6, "word_size": 4},
             "transformer": {"context": 4}, "lru": {"state_size": 5}}
    for arch in ARCHS:
        policy = make_policy(arch, hidden=8, **small.get(arch, {})).double()
        cores = [m for m in policy.modules() if isinstance(m, _CoreProtocol)]
        if arch == "ff":
            assert cores == [] and policy.state_keys == []
            continue
        (core,) = cores
        assert core.state_keys == policy.state_keys
        assert core.reads_window_start == (arch not in ("lstm", "gru"))
        primers = policy.make_tensordict_primer().primers
        shapes = core.state_shapes()
        for name, key in zip(core.state_names, core.state_keys):
            assert primers[key].shape == torch.Size(shapes[name])
            assert primers[key].dtype == torch.float64
        zeros = core.initial_state(2, torch.zeros((), dtype=torch.float64))
        assert {k: tuple(v.shape) for k, v in zeros.items()} == {k: (2, *s) for k, s in shapes.items()}
        assert all(not v.any() for v in zeros.values())


def test_an_unknown_arch_names_the_registered_ones():
    from memnav_rl.modules import ARCHS, make_policy

    assert ARCHS == ("ff", "lstm", "dnc", "dnc_reg", "gru", "transformer", "lru")
    with pytest.raises(ValueError, match=r"arch must be one of \('ff', 'lstm', .*'lru'\), got 'foo'"):
        make_policy("foo")
