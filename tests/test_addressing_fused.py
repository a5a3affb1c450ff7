"""memnav_rl.modules._addressing_fused: each fused autograd function against the equations
of memnav_rl.modules.addressing composed by autograd (values and gradients, float64)."""

import torch
from test_addressing import _gen, _simplex

from memnav_rl.modules import addressing as A
from memnav_rl.modules._addressing_fused import (
    _LinkAndDirectional,
    _ReadFromWritten,
    _WriteAndContent,
)


def test_link_and_directional_function_gives_the_products_with_l_t_and_their_w_gradient():
    g = _gen(3)
    batch, n, r = 4, 5, 2
    link = torch.rand(batch, n, n, generator=g, dtype=torch.float64) / n  # nonzero diagonal
    p = _simplex((batch, n), g, total=0.8)
    rho = _simplex((batch, r, n), g)
    w = _simplex((batch, n), g, total=0.6).requires_grad_()
    new = A.temporal_link(link, w, p)  # L_t by the formula, differentiable in w
    f, b = _LinkAndDirectional.apply(w, link, p, rho, new.detach())
    torch.testing.assert_close(f, torch.bmm(rho, new.transpose(1, 2)), atol=1e-12, rtol=0)
    torch.testing.assert_close(b, torch.bmm(rho, new), atol=1e-12, rtol=0)
    gf, gb = (torch.randn(batch, r, n, generator=g, dtype=torch.float64) for _ in range(2))
    # the reference differentiates through L_t's formula (the backward's expansion)
    (ref,) = torch.autograd.grad(
        (torch.bmm(rho, new.transpose(1, 2)) * gf).sum() + (torch.bmm(rho, new) * gb).sum(), w
    )
    (got,) = torch.autograd.grad((f * gf).sum() + (b * gb).sum(), w)
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)
    # one direction's gradient alone (the other None)
    (ref_f,) = torch.autograd.grad((torch.bmm(rho, A.temporal_link(link, w, p).transpose(1, 2)) * gf).sum(), w)
    f, _ = _LinkAndDirectional.apply(w, link, p, rho, new.detach())
    (got_f,) = torch.autograd.grad((f * gf).sum(), w)
    torch.testing.assert_close(got_f, ref_f, atol=1e-12, rtol=0)


def test_write_and_content_and_read_from_written_match_the_unfused_equations():
    g = _gen(5)
    batch, n, width, r = 3, 6, 4, 2
    memory = torch.randn(batch, n, width, generator=g, dtype=torch.float64)
    w = _simplex((batch, n), g, total=0.9)
    erase = torch.rand(batch, width, generator=g, dtype=torch.float64)
    vec = torch.randn(batch, width, generator=g, dtype=torch.float64)
    keys = torch.randn(batch, r, width, generator=g, dtype=torch.float64)
    rw = _simplex((batch, r, n), g)
    inputs = [t.clone().requires_grad_() for t in (w, erase, vec, keys, rw)]

    def unfused(w, erase, vec, keys, rw):
        new = A.erase_and_add(memory, w, erase, vec)
        dot = torch.bmm(keys, new.transpose(1, 2))
        return new, dot, new.pow(2).sum(-1), torch.bmm(rw, new)

    def fused(w, erase, vec, keys, rw):
        new, dot, sq = _WriteAndContent.apply(memory, w, erase, vec, keys)
        return new, dot, sq, _ReadFromWritten.apply(new.detach(), memory, w, erase, vec, rw)

    weights = [torch.randn(t.shape, generator=g, dtype=torch.float64)
               for t in unfused(*(t.detach() for t in inputs))]
    ref_out, got_out = unfused(*inputs), fused(*inputs)
    for ref, got in zip(ref_out, got_out):
        torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)
    ref = torch.autograd.grad(sum((o * c).sum() for o, c in zip(ref_out, weights)), inputs)
    got = torch.autograd.grad(sum((o * c).sum() for o, c in zip(got_out, weights)), inputs)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
