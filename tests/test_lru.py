"""LRU (Orvieto et al. 2023): the scan, |λ| < 1, the equations by hand, modes, resets, gradients."""

import math

import numpy as np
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

from memnav_rl.modules import LinearRecurrentUnit, LRUModule, linear_scan, make_policy


def _policy(**kw):
    torch.manual_seed(0)
    return make_policy("lru", hidden=16, **{"state_size": 6, **kw})


# --- the scan --------------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [1, 2, 3, 5, 8, 13])
def test_parallel_scan_equals_the_sequential_loop_in_float64(steps):
    g = torch.Generator().manual_seed(steps)
    shape = (3, steps, 4)
    modulus = torch.rand(shape, generator=g, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(shape, generator=g, dtype=torch.float64)
    a = torch.polar(modulus, phase)
    a[0, steps // 2] = 0  # a reset inside the window
    b = torch.complex(*torch.randn(2, *shape, generator=g, dtype=torch.float64))
    h, expected = torch.zeros(3, 4, dtype=torch.complex128), []
    for t in range(steps):
        h = a[:, t] * h + b[:, t]
        expected.append(h)
    torch.testing.assert_close(linear_scan(a, b), torch.stack(expected, 1), rtol=1e-13, atol=1e-13)


def test_parallel_scan_on_real_inputs():
    a = torch.tensor([[[0.5], [2.0], [0.0], [3.0]]], dtype=torch.float64)
    b = torch.tensor([[[1.0], [1.0], [4.0], [1.0]]], dtype=torch.float64)
    # 1; 2·1 + 1 = 3; 0·3 + 4 = 4; 3·4 + 1 = 13
    assert linear_scan(a, b).flatten().tolist() == [1.0, 3.0, 4.0, 13.0]


# --- the parametrisation -----------------------------------------------------------------


@pytest.mark.parametrize("r_min, r_max", [(0.0, 0.5), (0.5, 0.999), (0.9, 0.9999)])
def test_initial_eigenvalues_lie_on_the_ring_and_gamma_normalises(r_min, r_max):
    torch.manual_seed(0)
    lru = LinearRecurrentUnit(4, state_size=2000, r_min=r_min, r_max=r_max, max_phase=math.pi)
    modulus = lru.eigenvalues().abs().detach().double()
    assert float(modulus.min()) >= r_min - 1e-6 and float(modulus.max()) <= r_max + 1e-6
    # uniform on the ring: |λ|² is uniform in [r_min², r_max²] (mean in the middle)
    mid = (r_min**2 + r_max**2) / 2
    assert abs(float((modulus**2).mean()) - mid) < 0.03 * (r_max**2 - r_min**2) + 1e-9
    phase = torch.exp(lru.theta_log.detach())
    assert float(phase.max()) <= math.pi + 1e-6 and float(phase.min()) >= 0
    torch.testing.assert_close(lru.gamma().detach().double(), torch.sqrt(1 - modulus**2), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_modulus_is_below_one_for_every_nu(dtype):
    lru = LinearRecurrentUnit(2, state_size=7).to(dtype)
    with torch.no_grad():
        lru.nu_log.copy_(torch.tensor([-80.0, -30.0, -17.0, -5.0, 0.0, 3.0, 30.0], dtype=dtype))
    modulus = lru.eigenvalues().abs()
    assert bool((modulus < 1).all()) and bool((modulus >= 0).all())
    # away from the cap it is exactly the paper's exp(−exp(ν))
    torch.testing.assert_close(modulus[3:], torch.exp(-torch.exp(lru.nu_log[3:])).detach())
    # a long zero-input run decays: the state never grows
    h = torch.ones(1, 7, dtype=torch.complex128 if dtype == torch.float64 else torch.complex64)
    lam = lru.eigenvalues().detach()
    for _ in range(50):
        h = lam * h
    assert bool((h.abs() <= 1).all())


def test_gradient_steps_keep_the_modulus_below_one():
    """Plain SGD pushing every |λ| towards 1 (a reward for long memory) never crosses it."""
    lru = LinearRecurrentUnit(2, state_size=5)
    opt = torch.optim.SGD(lru.parameters(), lr=50.0)
    for _ in range(200):
        loss = -lru.eigenvalues().abs().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert bool((lru.eigenvalues().abs() < 1).all())


def test_bad_ring_or_phase_raise_naming_the_argument():
    with pytest.raises(ValueError, match="r_max"):
        LinearRecurrentUnit(3, r_min=0.5, r_max=1.0)
    with pytest.raises(ValueError, match="max_phase"):
        LinearRecurrentUnit(3, max_phase=0.0)
    with pytest.raises(ValueError, match="state_size"):
        make_policy("lru", state_size=0)
    with pytest.raises(ValueError, match="context"):
        make_policy("lru", context=4)


# --- the module against the equations, by hand -------------------------------------------


def test_module_follows_the_equations_with_a_reset_and_a_start_state():
    """numpy complex128 loop of h_t = λ h_{t−1} + γ (B x_t), y_t = Re(C h_t) + D x_t."""
    torch.manual_seed(0)
    module = LRUModule(5, state_size=4, in_key="x", out_key="y").double()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 7, 5, generator=g, dtype=torch.float64)
    is_init = torch.zeros(2, 7, 1, dtype=torch.bool)
    is_init[1, 0] = True
    is_init[0, 4] = True
    h0 = torch.randn(2, 2, 4, generator=g, dtype=torch.float64)
    td = TensorDict({"x": x, "is_init": is_init}, [2, 7])
    td["lru", "h_real"] = h0[:, 0, None].expand(2, 7, 4)
    td["lru", "h_imag"] = h0[:, 1, None].expand(2, 7, 4)
    with set_recurrent_mode(True), torch.no_grad():
        out = module(td)

    p = {k: v.detach().numpy() for k, v in module.lru.named_parameters()}
    lam = np.exp(-np.exp(p["nu_log"]) + 1j * np.exp(p["theta_log"]))
    gamma = np.exp(p["gamma_log"])
    bmat, cmat = p["B_real"] + 1j * p["B_imag"], p["C_real"] + 1j * p["C_imag"]
    for b in range(2):
        h = h0[b, 0].numpy() + 1j * h0[b, 1].numpy()
        for t in range(7):
            if is_init[b, t]:
                h = np.zeros_like(h)
            h = lam * h + gamma * (bmat @ x[b, t].numpy())
            y = (cmat @ h).real + p["D"] * x[b, t].numpy()
            np.testing.assert_allclose(out["y"][b, t].numpy(), y, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(out["next", "lru", "h_real"][b, t].numpy(), h.real, atol=1e-12)
            np.testing.assert_allclose(out["next", "lru", "h_imag"][b, t].numpy(), h.imag, atol=1e-12)


# --- modes, resets, different episode ends -------------------------------------------------


def test_sequential_equals_recurrent_with_a_mid_window_reset_and_a_carried_state():
    policy = _policy()
    warm = episode_batch([[0]] * 3, 4, seed=3)
    _, states = run_sequential(policy, warm)
    start = states[:, -1]  # a non-zero carried state
    data = episode_batch([[2], [], [1, 4]], 6, seed=4)
    seq, seq_next = run_sequential(policy, data, start)
    rec = run_recurrent(policy, data, start)
    torch.testing.assert_close(rec["features"], seq["features"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rec["logits"], seq["logits"], atol=1e-5, rtol=1e-5)
    for key in policy.state_keys:
        torch.testing.assert_close(rec.get(("next", *key)), seq_next[key], atol=1e-5, rtol=1e-5)
    # only the first step's stored state is read: garbage at later steps changes nothing
    td = data.select("observation", "is_init").clone()
    td.update(start.unsqueeze(1).expand(3, 6).clone())
    td["lru", "h_real"][:, 1:] = 1e3
    with set_recurrent_mode(True):
        again = policy(td)
    torch.testing.assert_close(again["features"], rec["features"])


def test_episodes_ending_at_different_times_match_each_episode_run_alone():
    policy = _policy()
    data = episode_batch([[0, 3], [0, 5, 6], [0], [0, 1, 2, 7]], 9, seed=5)
    alone = run_episodes_alone(policy, data)
    seq, _ = run_sequential(policy, data)
    rec = run_recurrent(policy, data)
    torch.testing.assert_close(seq["features"], alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rec["features"], alone, atol=1e-5, rtol=1e-5)


# --- gradients ----------------------------------------------------------------------------


def test_gradients_reach_only_the_expected_parameters():
    policy = _policy()
    _, states = run_sequential(policy, episode_batch([[0]] * 3, 3, seed=6))
    start = states[:, -1].apply(lambda v: v.detach().clone().requires_grad_())
    data = episode_batch([[3], [3], [3]], 6, seed=7)  # every row resets at step 3

    def grads(step, on="logits"):
        policy.zero_grad(set_to_none=True)
        for v in start.values(True, True):
            v.grad = None
        out = run_recurrent(policy, data, start)
        out[on][:, step].sum().backward()
        named = dict(policy.named_parameters())
        return {n: p.grad for n, p in named.items()}, {k: start[k].grad for k in policy.state_keys}

    def nonzero(g):
        return g is not None and bool(g.abs().sum() > 0)

    # at the reset step the history (and so λ: ν, θ) plays no part; γ, B, C, D do
    g, gs = grads(3)
    lru_names = {n.rsplit(".", 1)[-1]: n for n in g if ".lru." in n}
    for name in ("nu_log", "theta_log"):
        assert not nonzero(g[lru_names[name]]), name
    for name in ("gamma_log", "B_real", "B_imag", "C_real", "C_imag", "D"):
        assert nonzero(g[lru_names[name]]), name
    assert not any(nonzero(v) for v in gs.values()), "the carried state must not matter after a reset"
    # two steps later (no reset in between) λ matters again; before the reset the start state does
    g, _ = grads(5)
    assert all(nonzero(g[lru_names[n]]) for n in ("nu_log", "theta_log"))
    _, gs = grads(2)
    assert all(nonzero(v) for v in gs.values())
    # a loss on the features never reaches the readout
    g, _ = grads(2, on="features")
    readout = [n for n in g if n.startswith("module.0.module.3.")]
    assert readout and not any(nonzero(g[n]) for n in readout)
    assert all(nonzero(g[n]) for n in g if n not in readout)


# --- TorchRL plumbing: primer, checkpoint, slim windows ----------------------------------------


def test_checkpoint_round_trip_rebuilds_the_same_policy(tmp_path):
    from memnav_rl.trainers.checkpoint import load_policy, save_checkpoint

    policy = _policy(r_min=0.2, r_max=0.9)
    path = save_checkpoint(tmp_path / "lru.pt", policy, None, {"model": policy.config}, {"frames": 0})
    loaded, config = load_policy(path)
    assert config["model"]["state_size"] == 6 and config["model"]["r_max"] == 0.9
    data = episode_batch([[0, 2], [0]], 4, seed=8)
    torch.testing.assert_close(run_recurrent(loaded, data)["logits"], run_recurrent(policy, data)["logits"])


def test_wrong_state_shape_and_missing_is_init_raise():
    policy = _policy()
    td = TensorDict({"observation": torch.zeros(2, 145)}, [2])
    td["lru", "h_real"] = torch.zeros(2, 5)
    td["is_init"] = torch.zeros(2, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="shape"):
        policy(td)
    td["lru", "h_real"] = torch.zeros(2, 6)
    with pytest.raises(KeyError, match="InitTracker"):
        policy(td.exclude("is_init"))


def test_slim_windows_give_the_loss_and_gradients_of_the_full_ones():
    check_slim_windows("lru", {"state_size": 6})
