"""memnav_rl.modules.lstm: the LSTM core against torch's LSTM cell by hand, its checks, its
renamable flag and keys, and its primer's dtype."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import LSTMModule, set_recurrent_mode

from memnav_rl.modules.lstm import LSTM_KEYS, LSTMCore


def _core(**kw):
    torch.manual_seed(0)
    return LSTMCore(4, 3, in_key="x", out_key="y", **kw)


def _cell(core: LSTMCore) -> torch.nn.LSTMCell:
    cell = torch.nn.LSTMCell(4, 3)
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(cell, name).copy_(getattr(core.lstm, f"{name}_l0"))
    return cell


def test_both_modes_are_the_lstm_cell_by_hand_with_a_reset_inside_the_window():
    core = _core()
    cell = _cell(core)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 5, 4, generator=g)
    is_init = torch.zeros(2, 5, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True
    h, c, expected = torch.zeros(2, 3), torch.zeros(2, 3), []
    with torch.no_grad():
        for t in range(5):
            h = torch.where(is_init[:, t], 0.0, h)
            c = torch.where(is_init[:, t], 0.0, c)
            h, c = cell(x[:, t], (h, c))
            expected.append(h)
        expected = torch.stack(expected, 1)
        # sequential: the state carried by hand, as a collector does
        td = TensorDict(x=x[:, 0], is_init=is_init[:, 0], batch_size=[2])
        for t in range(5):
            td["x"], td["is_init"] = x[:, t], is_init[:, t]
            out = core(td.clone())
            torch.testing.assert_close(out["y"], expected[:, t], atol=1e-6, rtol=1e-6)
            for key in LSTM_KEYS:
                td[key] = out["next", key]
        # recurrent: the zero state the primer leaves at every episode start
        stored = TensorDict(x=x, is_init=is_init, batch_size=[2, 5])
        for key in LSTM_KEYS:
            stored[key] = torch.zeros(2, 5, 1, 3)
        with set_recurrent_mode(True):
            rec = core(stored)
    torch.testing.assert_close(rec["y"], expected, atol=1e-6, rtol=1e-6)


def test_state_checks_renamed_flag_and_keys_and_the_protocol():
    core = _core(is_init_key="first", state_keys=(("m", "h"), ("m", "c")))
    assert isinstance(core, LSTMModule)
    assert core.state_keys == [("m", "h"), ("m", "c")]
    assert core.state_shapes() == {"h": (1, 3), "c": (1, 3)}
    assert (core.in_key, core.out_key, core.output_size) == ("x", "y", 3)
    x, h = torch.randn(2, 4), torch.randn(2, 1, 3)
    td = TensorDict({"x": x, "first": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    td["m", "h"], td["m", "c"] = h, torch.zeros(2, 3)
    with pytest.raises(ValueError, match=r"LSTM state \('m', 'c'\) has shape \(2, 3\)"):
        core(td.clone())
    td["m", "c"] = h.clone()
    with pytest.raises(KeyError, match="InitTracker"):
        core(td.exclude("first"))
    kept = core(td.clone())
    reset = core(td.clone().set("first", torch.ones(2, 1, dtype=torch.bool)))
    bare = core(TensorDict({"x": x}, [2]))
    torch.testing.assert_close(reset["y"], bare["y"])
    assert (kept["y"] - reset["y"]).abs().max() > 1e-4
    assert "is_init" not in reset.keys()
    with pytest.raises(ValueError, match="must end in different names"):
        LSTMCore(4, 3, state_keys=(("a", "h"), ("b", "h")))


def test_the_primer_follows_the_parameters_dtype():
    primer = _core().double().make_tensordict_primer()
    for key in LSTM_KEYS:
        spec = primer.primers[key]
        assert spec.shape == torch.Size([1, 3]) and spec.dtype == torch.float64
