"""_direct_call: a TensorDict module chain run without its per-module wrappers.

The reference is the chain run as tensordict runs it (``TensorDictSequential.__call__``):
the same keys, the same tensors bit for bit, and every case the direct call does not
cover handed to the wrappers (hooks, missing inputs, ``skip_existing``).
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential, set_skip_existing
from torch import nn

from memnav_rl.modules._direct_call import direct_chain, run_chain


class _Pair(nn.Module):
    """Two outputs: x + 1 and 2 x."""

    def forward(self, x):
        return x + 1, 2 * x


class _AsDict(nn.Module):
    """A dict output, which TensorDictModule maps to its out_keys by name."""

    def forward(self, x):
        return {"q": x - 1, "p": x * x}


class _NewTensorDict(TensorDictModule):
    """A module (not a plain TensorDictModule) that returns a new tensordict."""

    def forward(self, tensordict):
        out = tensordict.clone()
        out.set("fresh", tensordict.get("b") * 3)
        return out


def _chain():
    torch.manual_seed(0)
    inner = TensorDictSequential(
        TensorDictModule(nn.Linear(3, 4), ["x"], [("h", "a")]),
        TensorDictModule(_Pair(), [("h", "a")], ["b", "_"]),
    )
    return TensorDictSequential(
        inner,
        TensorDictModule(_AsDict(), ["b"], ["p", "q"]),
        TensorDictModule(nn.Tanh(), ["q"], ["out"]),
    )


def _data(batch=5):
    g = torch.Generator().manual_seed(1)
    return TensorDict({"x": torch.randn(batch, 3, generator=g)}, [batch])


def _assert_same(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key


def test_flattening_lists_the_leaves_in_order_and_every_plain_sequence():
    seq = _chain()
    leaves, sequences = direct_chain(seq)
    assert [type(m.module).__name__ for m in leaves] == ["Linear", "_Pair", "_AsDict", "Tanh"]
    assert sequences == [seq, seq.module[0]]


def test_the_direct_run_writes_what_the_wrappers_write_bit_for_bit():
    seq = _chain()
    expected = seq(_data())
    got = run_chain(*direct_chain(seq), _data())
    _assert_same(got, expected)
    # "_" outputs are dropped, dict outputs mapped by name, as TensorDictModule does
    assert "_" not in got.keys()
    torch.testing.assert_close(got["out"], torch.tanh(got["b"] - 1), rtol=0, atol=0)
    torch.testing.assert_close(got["p"], got["b"] ** 2, rtol=0, atol=0)


def test_gradients_through_the_direct_run_equal_the_wrappers():
    grads = []
    for direct in (True, False):
        seq = _chain()
        data = _data()
        out = run_chain(*direct_chain(seq), data) if direct else seq(data)
        out["out"].sum().backward()
        grads.append([p.grad.clone() for p in seq.parameters()])
    for a, b in zip(*grads):
        assert torch.equal(a, b)


def test_a_hooked_layer_runs_through_its_wrapper_and_its_hook_fires():
    seq = _chain()
    calls = []
    seq.module[1].register_forward_hook(lambda mod, args, out: calls.append(mod))
    out = run_chain(*direct_chain(seq), _data())
    assert calls == [seq.module[1]]
    _assert_same(out, _chain()(_data()))


def test_a_hooked_sequence_or_skip_existing_leaves_the_whole_call_to_the_wrappers():
    seq = _chain()
    chain = direct_chain(seq)
    handle = seq.module[0].register_forward_pre_hook(lambda mod, args: None)
    assert run_chain(*chain, _data()) is None
    handle.remove()
    assert run_chain(*chain, _data()) is not None
    with set_skip_existing(True):
        assert run_chain(*chain, _data()) is None


def test_a_missing_input_gets_the_wrappers_behaviour():
    seq = _chain()
    data = TensorDict({"y": torch.zeros(2, 3)}, [2])
    with pytest.raises(Exception) as direct:
        run_chain(*direct_chain(seq), data.clone())
    with pytest.raises(Exception) as wrapped:
        seq(data.clone())
    assert type(direct.value) is type(wrapped.value)


def test_a_module_returning_a_new_tensordict_hands_it_on_as_the_sequence_does():
    torch.manual_seed(0)
    seq = TensorDictSequential(
        TensorDictModule(nn.Linear(3, 2), ["x"], ["b"]),
        _NewTensorDict(nn.Identity(), ["b"], ["fresh"]),
        TensorDictModule(nn.ReLU(), ["fresh"], ["last"]),
    )
    data = _data()
    got = run_chain(*direct_chain(seq), data)
    expected = seq(_data())
    _assert_same(got, expected)
    assert "last" not in data.keys() and "b" in data.keys()
