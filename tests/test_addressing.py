"""Each DNC addressing formula against an independent (loop / brute-force) computation."""

import itertools
import math

import pytest
import torch

from memnav_rl.modules import addressing as A


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _simplex(shape, gen, total=1.0):
    """Random non-negative rows summing to ``total`` (a sub-probability vector)."""
    x = torch.rand(*shape, generator=gen, dtype=torch.float64) ** 3
    return total * x / x.sum(-1, keepdim=True)


# --- content addressing ---------------------------------------------------------------


def test_content_weights_match_loop_cosine_softmax():
    g = _gen(0)
    m = torch.randn(3, 7, 5, generator=g, dtype=torch.float64)
    k = torch.randn(3, 2, 5, generator=g, dtype=torch.float64)
    beta = 1 + torch.rand(3, 2, generator=g, dtype=torch.float64) * 5
    got = A.content_weights(m, k, beta, eps=1e-12)
    for b, h in itertools.product(range(3), range(2)):
        sims = [
            float(k[b, h] @ m[b, i]) / (float(k[b, h].norm()) * float(m[b, i].norm()))
            for i in range(7)
        ]
        z = [math.exp(float(beta[b, h]) * s) for s in sims]
        expected = torch.tensor([v / sum(z) for v in z], dtype=torch.float64)
        torch.testing.assert_close(got[b, h], expected, atol=1e-9, rtol=0)


def test_content_weights_all_zero_memory_is_uniform_with_finite_gradients():
    m = torch.zeros(2, 6, 4, requires_grad=True)
    k = torch.randn(2, 3, 4, generator=_gen(8))
    k[0] = 0.0  # a zero key as well
    k.requires_grad_()
    beta = torch.full((2, 3), 2.0, requires_grad=True)
    w = A.content_weights(m, k, beta)
    torch.testing.assert_close(w, torch.full((2, 3, 6), 1 / 6))
    (w * torch.randn(2, 3, 6, generator=_gen(1))).sum().backward()
    for t in (m, k, beta):
        assert t.grad is not None and torch.isfinite(t.grad).all()
    assert m.grad.abs().sum() > 0  # the gradient is informative, not just finite


def test_oneplus_is_one_plus_softplus():
    x = torch.linspace(-20, 20, 41)
    torch.testing.assert_close(A.oneplus(x), 1 + torch.log1p(torch.exp(x)))
    assert (A.oneplus(x) >= 1).all()


# --- usage and allocation ----------------------------------------------------------------


def test_retention_and_usage_match_elementwise_formula():
    g = _gen(2)
    free = torch.rand(4, 3, generator=g)
    rw = _simplex((4, 3, 8), g).float()
    psi = A.retention(free, rw)
    expected = torch.ones(4, 8)
    for r in range(3):
        expected = expected * (1 - free[:, r : r + 1] * rw[:, r])
    torch.testing.assert_close(psi, expected)
    u_prev = torch.rand(4, 8, generator=g)
    ww = _simplex((4, 8), g).float()
    u = A.usage(u_prev, ww, psi)
    torch.testing.assert_close(u, (u_prev + ww - u_prev * ww) * psi)
    assert ((u >= 0) & (u <= 1)).all()


def _allocation_loop(u):
    """Brute force a_t[φ_j] = (1 − u[φ_j]) Π_{i<j} u[φ_i] with a Python sort per sample."""
    out = torch.zeros_like(u)
    for b in range(u.shape[0]):
        order = sorted(range(u.shape[1]), key=lambda i: (float(u[b, i]), i))
        prod = 1.0
        for j in order:
            out[b, j] = (1 - u[b, j]) * prod
            prod *= float(u[b, j])
    return out


@pytest.mark.parametrize("n", [1, 2, 5, 33])
def test_allocation_matches_loop_and_is_bounded(n):
    g = _gen(n)
    u = torch.rand(6, n, generator=g, dtype=torch.float64)
    u[0] = 1.0  # full memory
    u[1] = 0.0  # empty memory: all ties, the lowest index wins
    a = A.allocation(u)
    torch.testing.assert_close(a, _allocation_loop(u), atol=1e-12, rtol=0)
    assert (a >= 0).all() and (a.sum(-1) <= 1 + 1e-12).all()
    assert a[0].abs().max() == 0
    assert a[1, 0] == 1 and a[1, 1:].abs().sum() == 0


def test_allocation_gradcheck_float64():
    g = _gen(3)
    u = torch.rand(3, 6, generator=g, dtype=torch.float64) * 0.9 + 0.05
    assert torch.autograd.gradcheck(A.allocation, (u.requires_grad_(),))


def test_write_weighting_interpolates_allocation_and_content():
    a = torch.tensor([[0.7, 0.2, 0.0]])
    c = torch.tensor([[0.1, 0.3, 0.6]])
    w = A.write_weighting(a, c, torch.tensor([[0.4]]), torch.tensor([[0.5]]))
    expected = 0.5 * (0.4 * a + 0.6 * c)
    torch.testing.assert_close(w, expected)


def test_erase_and_add_matches_loop():
    g = _gen(4)
    m = torch.randn(2, 4, 3, generator=g)
    w = torch.rand(2, 4, generator=g)
    e = torch.rand(2, 3, generator=g)
    v = torch.randn(2, 3, generator=g)
    got = A.erase_and_add(m, w, e, v)
    for b, i, j in itertools.product(range(2), range(4), range(3)):
        expected = m[b, i, j] * (1 - w[b, i] * e[b, j]) + w[b, i] * v[b, j]
        assert abs(float(got[b, i, j] - expected)) < 1e-6


# --- temporal links ----------------------------------------------------------------------


def _link_loop(link, w, p):
    out = torch.empty_like(link)
    B, N = w.shape
    for b, i, j in itertools.product(range(B), range(N), range(N)):
        out[b, i, j] = (
            0.0 if i == j else (1 - w[b, i] - w[b, j]) * link[b, i, j] + w[b, i] * p[b, j]
        )
    return out


def test_temporal_link_matches_loop_with_exact_zero_diagonal():
    g = _gen(5)
    link = torch.rand(3, 5, 5, generator=g, dtype=torch.float64) / 5
    w = _simplex((3, 5), g, total=0.8)
    p = _simplex((3, 5), g, total=0.9)
    got = A.temporal_link(link, w, p)
    torch.testing.assert_close(got, _link_loop(link, w, p), atol=1e-12, rtol=0)
    assert (torch.diagonal(got, dim1=-2, dim2=-1) == 0).all()


def test_precedence_matches_formula():
    p = torch.tensor([[0.5, 0.25, 0.0]])
    w = torch.tensor([[0.0, 0.2, 0.6]])
    torch.testing.assert_close(A.precedence(p, w), 0.2 * p + w)


def test_directional_weights_equal_products_with_new_link():
    g = _gen(6)
    link = torch.rand(4, 7, 7, generator=g, dtype=torch.float64) / 7  # nonzero diagonal too
    w = _simplex((4, 7), g, total=0.7)
    p = _simplex((4, 7), g, total=0.9)
    rho = _simplex((4, 3, 7), g)
    f, b = A.directional_weights(link, w, p, rho)
    new_link = _link_loop(link, w, p)
    torch.testing.assert_close(f, rho @ new_link.transpose(1, 2), atol=1e-12, rtol=0)
    torch.testing.assert_close(b, rho @ new_link, atol=1e-12, rtol=0)


def test_scripted_writes_give_one_hot_transitions():
    """Writing slots 0, 1, 2 in turn: L[1,0] = L[2,1] = 1; forward 0→1→2, backward 2→1→0."""
    n = 5
    link = torch.zeros(1, n, n)
    p = torch.zeros(1, n)
    for slot in (0, 1, 2):
        w = torch.nn.functional.one_hot(torch.tensor([slot]), n).float()
        link = A.temporal_link(link, w, p)
        p = A.precedence(p, w)
    expected = torch.zeros(1, n, n)
    expected[0, 1, 0] = expected[0, 2, 1] = 1
    torch.testing.assert_close(link, expected)
    torch.testing.assert_close(p, torch.nn.functional.one_hot(torch.tensor([2]), n).float())
    eye = torch.eye(n).unsqueeze(0)  # read head r sits on slot r
    no_write = torch.zeros(1, n)
    f, b = A.directional_weights(link, no_write, p, eye)
    # forward from slot 0 lands on 1, from 1 on 2, from 2 nowhere (2 was the last write)
    assert f[0, 0].argmax() == 1 and f[0, 0, 1] == 1 and f[0, 0].sum() == 1
    assert f[0, 1].argmax() == 2 and f[0, 1, 2] == 1 and f[0, 1].sum() == 1
    assert f[0, 2].sum() == 0
    # backward from slot 2 lands on 1, from 1 on 0, from 0 nowhere
    assert b[0, 2, 1] == 1 and b[0, 2].sum() == 1
    assert b[0, 1, 0] == 1 and b[0, 1].sum() == 1
    assert b[0, 0].sum() == 0


def test_read_weighting_and_read_vectors():
    g = _gen(7)
    b, c, f = (_simplex((2, 3, 4), g).float() for _ in range(3))
    modes = torch.softmax(torch.randn(2, 3, 3, generator=g), -1)
    w = A.read_weighting(b, c, f, modes)
    torch.testing.assert_close(w, modes[..., :1] * b + modes[..., 1:2] * c + modes[..., 2:] * f)
    assert (w.sum(-1) <= 1 + 1e-6).all()
    m = torch.randn(2, 4, 5, generator=g)
    r = A.read_vectors(m, w)
    torch.testing.assert_close(r, torch.einsum("brn,bnw->brw", w, m))


def test_link_and_directional_matches_unfused_values_and_gradient():
    """The fused pass gives L_t, f, b of the formulas and the same gradient w.r.t. w^w_t."""
    g = _gen(11)
    batch, n, r = 9, 6, 2
    link = torch.rand(batch, n, n, generator=g, dtype=torch.float64) / n  # nonzero diagonal
    p = _simplex((batch, n), g, total=0.9)
    rho = _simplex((batch, r, n), g)
    w = _simplex((batch, n), g, total=0.7).requires_grad_()
    gf, gb = (torch.randn(batch, r, n, generator=g, dtype=torch.float64) for _ in range(2))

    f_ref, b_ref = A.directional_weights(link, w, p, rho)
    (grad_ref,) = torch.autograd.grad((f_ref * gf).sum() + (b_ref * gb).sum(), w)
    buffer = torch.full((batch, 3, n, n), float("nan"), dtype=torch.float64)
    new, f, b = A.link_and_directional(link, w, p, rho, out=buffer[:, 1])
    assert new.data_ptr() == buffer[:, 1].data_ptr()
    torch.testing.assert_close(new, _link_loop(link, w.detach(), p), atol=1e-12, rtol=0)
    assert torch.isnan(buffer[:, [0, 2]]).all()  # only its own slice is written
    torch.testing.assert_close(f, f_ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(b, b_ref, atol=1e-12, rtol=0)
    (grad,) = torch.autograd.grad((f * gf).sum() + (b * gb).sum(), w)
    torch.testing.assert_close(grad, grad_ref, atol=1e-12, rtol=0)
    assert torch.autograd.gradcheck(
        lambda w: A.link_and_directional(link, w, p, rho)[1:], (w.detach().requires_grad_(),)
    )
    with pytest.raises(ValueError, match="prev_link"):
        A.link_and_directional(link.requires_grad_(), w, p, rho)
