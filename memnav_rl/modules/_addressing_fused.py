"""The autograd functions behind the fused forms of :mod:`memnav_rl.modules.addressing`.

Each one computes a few of Graves et al.'s equations in one node, for a step whose memory
state is detached from the previous one (the paper's truncated gradient), with the backward
pass written out from the equations: the gradients of M_t's and L_t's uses go straight to
the write weighting, erase and write vectors and keys, without ``[B, N, W]`` or ``[B, N,
N]`` gradients of M_t and L_t. The public entry points, with shapes and examples, are
:func:`~memnav_rl.modules.addressing.link_and_directional`,
:func:`~memnav_rl.modules.addressing.write_and_read_content` and
:func:`~memnav_rl.modules.addressing.read_vectors_written`; they check their inputs and
call these. Pure torch: this module imports nothing from the package.
"""

from __future__ import annotations

import torch


class _LinkAndDirectional(torch.autograd.Function):
    """f = L_t ρ and b = L_tᵀ ρ from L_t (given, no gradient) with the gradient w.r.t. w^w_t
    only, expanded through L_t's formula on L_{t−1} (see ``addressing.link_and_directional``)."""

    @staticmethod
    def forward(ctx, w, prev_link, prev_precedence, rho, link):
        forward = rho.new_empty(rho.shape)
        backward = rho.new_empty(rho.shape)
        torch.bmm(rho, link.transpose(1, 2), out=forward)
        torch.bmm(rho, link, out=backward)
        ctx.save_for_backward(prev_precedence, rho)  # f and b are linear in w
        # Kept outside save_for_backward: L_{t−1} may be a time slice of a buffer whose
        # later slices are written afterwards (which bumps the shared version counter);
        # this slice itself is never written again.
        ctx.prev_link = prev_link
        ctx.set_materialize_grads(False)
        return forward, backward

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_f, grad_b):
        # With L = L_{t−1}, d = diag L and, for one head, ρ, g_f, g_b (i ≠ j in L_t's formula):
        #   ∂/∂w_k Σ_i g_f,i f_i = g_f,k (p·ρ − p_k ρ_k − (Lρ)_k + d_k ρ_k) − ρ_k ((Lᵀg_f)_k − d_k g_f,k)
        #   ∂/∂w_k Σ_j g_b,j b_j = ρ_k (p·g_b − p_k g_b,k − (L g_b)_k + d_k g_b,k) − g_b,k ((Lᵀρ)_k − d_k ρ_k)
        prev_precedence, rho = ctx.saved_tensors
        prev_link = ctx.prev_link
        num_reads = rho.shape[1]
        grad_f = torch.zeros_like(rho) if grad_f is None else grad_f
        grad_b = torch.zeros_like(rho) if grad_b is None else grad_b
        # Rows [g_f; ρ]·L give [Lᵀ g_f; Lᵀ ρ]; rows [g_b; ρ]·Lᵀ give [L g_b; L ρ].
        left = torch.cat([grad_f, rho], dim=1)
        right = torch.cat([grad_b, rho], dim=1)
        lt_prod = torch.bmm(left, prev_link)
        l_prod = torch.bmm(right, prev_link.transpose(1, 2))
        lt_gf, lt_rho = lt_prod[:, :num_reads], lt_prod[:, num_reads:]
        l_gb, l_rho = l_prod[:, :num_reads], l_prod[:, num_reads:]
        d = torch.diagonal(prev_link, dim1=-2, dim2=-1).unsqueeze(1)
        p = prev_precedence.unsqueeze(1)
        p_rho = (p * rho).sum(-1, keepdim=True)
        p_gb = (p * grad_b).sum(-1, keepdim=True)
        from_f = grad_f * (p_rho - p * rho - l_rho + d * rho) - rho * (lt_gf - d * grad_f)
        from_b = rho * (p_gb - p * grad_b - l_gb + d * grad_b) - grad_b * (lt_rho - d * rho)
        return (from_f + from_b).sum(1), None, None, None, None


class _WriteAndContent(torch.autograd.Function):
    """M_t = M + w(v − M∘e), the read keys' dot products with M_t and ‖M_t[i]‖², grads to w, e, v, k."""

    @staticmethod
    def forward(ctx, memory, w, erase, write_vector, keys):
        v_minus = write_vector.unsqueeze(-2) - memory * erase.unsqueeze(-2)  # v − M∘e
        new = torch.addcmul(memory, w.unsqueeze(-1), v_minus)
        dot = torch.bmm(keys, new.transpose(1, 2))
        sq_norms = torch.linalg.vector_norm(new, dim=-1).square_()
        ctx.save_for_backward(memory, new, v_minus, w, erase, write_vector, keys)
        ctx.set_materialize_grads(False)
        return new, dot, sq_norms

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_new, grad_dot, grad_sq):
        # M_t[i, w] = M[i, w] + w_i (v_w − M[i, w] e_w) with M = M_{t−1} detached. A gradient
        # G on M_t gives  ∂w_i = Σ_w G[i, w](v − M∘e)[i, w],  ∂e_w = −Σ_i G[i, w] M[i, w] w_i,
        # ∂v_w = Σ_i G[i, w] w_i; dot = k M_tᵀ gives G = Σ_r g_dot[r, i] k_r and ∂k = g_dot M_t;
        # ‖M_t[i]‖² gives G = 2 g_sq[i] M_t[i]. Only the explicit G is formed as [B, N, W].
        memory, new, v_minus, w, erase, write_vector, keys = ctx.saved_tensors
        gw = torch.zeros_like(w)
        ge = torch.zeros_like(erase)
        gv = torch.zeros_like(write_vector)
        gk = None
        if grad_new is not None:
            gw = gw + (grad_new * v_minus).sum(-1)
            gm_w = torch.bmm(w.unsqueeze(1), grad_new).squeeze(1)  # Σ_i w_i G[i, :]
            gv = gv + gm_w
            ge = ge - torch.bmm(w.unsqueeze(1), grad_new * memory).squeeze(1)
        if grad_dot is not None:
            grad_dot = grad_dot.contiguous()
            gk = torch.bmm(grad_dot, new)
            ke = keys * erase.unsqueeze(1)  # [B, R, W]
            ke_m = torch.bmm(ke, memory.transpose(1, 2))  # (k∘e)·M[i]
            kv = (keys * write_vector.unsqueeze(1)).sum(-1, keepdim=True)  # k·v
            gw = gw + (grad_dot * (kv - ke_m)).sum(1)
            gdw = torch.bmm(grad_dot * w.unsqueeze(1), memory)  # Σ_i g[r, i] w_i M[i, :]
            ge = ge - (keys * gdw).sum(1)
            gv = gv + (keys * (grad_dot * w.unsqueeze(1)).sum(-1, keepdim=True)).sum(1)
        if grad_sq is not None:
            gsw = (2.0 * grad_sq * w).unsqueeze(1)  # [B, 1, N]
            mt_m = new * memory
            gw = gw + 2.0 * grad_sq * (new * v_minus).sum(-1)
            ge = ge - torch.bmm(gsw, mt_m).squeeze(1)
            gv = gv + torch.bmm(gsw, new).squeeze(1)
        return None, gw, ge, gv, gk


class _ReadFromWritten(torch.autograd.Function):
    """r = w^r M_t with M_t = M + w(v − M∘e) given, gradients to w^r, w, e, v."""

    @staticmethod
    def forward(ctx, new, memory, w, erase, write_vector, read_weights):
        ctx.save_for_backward(new, memory, w, erase, write_vector, read_weights)
        return torch.bmm(read_weights, new)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        # G = w^rᵀ g on M_t, pushed through M_t's formula without forming it (see above).
        new, memory, w, erase, write_vector, rw = ctx.saved_tensors
        # The incoming gradient is often a strided view (a slice of a concatenation's
        # gradient); batched products with such operands take a path several times slower.
        grad = grad.contiguous()
        g_rw = torch.bmm(grad, new.transpose(1, 2))
        ge_m = torch.bmm(grad * erase.unsqueeze(1), memory.transpose(1, 2))  # (g∘e)·M[i]
        gv_dot = (grad * write_vector.unsqueeze(1)).sum(-1, keepdim=True)  # g·v
        gw = (rw * (gv_dot - ge_m)).sum(1)
        rw_w = rw * w.unsqueeze(1)
        ge = -(grad * torch.bmm(rw_w, memory)).sum(1)
        gv = (grad * rw_w.sum(-1, keepdim=True)).sum(1)
        return None, None, gw, ge, gv, g_rw
