"""One DNC memory step with a truncated gradient, compiled for the CPU (numba).

The paper trains the DNC without backpropagation through the memory across time steps:
the state (M, u, L, p, w^r, w^w) entering a step is a constant, and the only output of the
step that carries a gradient is the read vectors r_t (they feed the policy's last layer).
Then the whole step is a function  interface ξ_t → r_t  with a closed-form backward pass,
and it is run here as two compiled loops over the batch (:func:`_step_forward`,
:func:`_step_backward`) instead of about a hundred small tensor operations and their
autograd nodes: per sample, the link matrix is read once and written once forward and
read once backward.

The maths is :meth:`DNCMemory.interface` then :mod:`memnav_rl.modules.addressing`'s, in
the same order (Graves et al. 2016, Methods); ``tests/test_memory_kernel.py`` checks
values and gradients against that composition of tensor operations and against finite
differences. The backward pass, for one sample, with G = ∂ℓ/∂r (``[R, W]``):

* reads r = w^r M_t:  ∂w^r = G M_tᵀ,  ∂M_t = w^rᵀ G.
* read modes w^r = π₀ b + π₁ c^r + π₂ f:  ∂π_m = Σ_n ∂w^r ∘ (b, c^r, f)_m.
* content c = softmax(β cos), cos = k·M[n] / (‖k‖ ‖M[n]‖ + ε):  the softmax's backward,
  then ∂(k·M[n]) = ∂cos / D_n and ∂D_n = −∂cos cos / D_n with D_n = ‖k‖ ‖M[n]‖ + ε,
  through ‖x‖ = sqrt(Σx² + ε) with ∂‖x‖/∂x = x / ‖x‖.
* link L_t[i, j] = (1 − w_i − w_j) L[i, j] + w_i p_j (i ≠ j), f = L_t ρ, b = L_tᵀ ρ:
  with C_ij = Σ_r ∂f_ri ρ_rj + ∂b_rj ρ_ri,  ∂w_i += C_ij (p_j − L[i, j]),  ∂w_j −= C_ij L[i, j].
* erase-then-add M_t = M + w(v − M∘e):  ∂w_n = Σ_k ∂M_t (v − M∘e),  ∂e = −Σ_n ∂M_t M w_n,
  ∂v = Σ_n ∂M_t w_n.
* write weighting w = g^w (g^a a + (1 − g^a) c^w), then the write content as above on M.
* allocation a[φ_j] = (1 − s_j) P_j, P_j = Π_{i<j} s_i (s = sorted usage): ∂s_m =
  P_m (Q_m − ∂a_m) with Q_m = ∂a_{m+1} (1 − s_{m+1}) + s_{m+1} Q_{m+1}, Q_{N−1} = 0 (no
  division by a usage, so exact at u = 0); the sort's discontinuities are ignored.
* usage u = ū ψ with ψ = Π_r (1 − f_r w^r_{t−1,r}):  ∂f_r = −Σ_n ∂u_n ū_n w^r_{t−1,r,n}
  Π_{r'≠r} (1 − f_{r'} w^r_{t−1,r',n}).
* the interface's nonlinearities: oneplus' = sigmoid (1 above softplus' threshold 20),
  sigmoid' = σ(1 − σ), softmax over the three read modes.

The loops run on one thread (see :mod:`memnav_rl.experts.planner` for why).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from numba import njit

_DTYPES = (torch.float32, torch.float64)
_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
# Reassociation lets LLVM vectorise the dot products and sums (a different summation order,
# as any BLAS takes); no other IEEE rule is relaxed.
_FAST = {"reassoc", "contract"}


@njit(cache=True, fastmath=_FAST)
def _softmax_into(z, out):  # pragma: no cover - compiled
    top = z[0]
    for n in range(1, z.shape[0]):
        if z[n] > top:
            top = z[n]
    total = z[0] - z[0]
    for n in range(z.shape[0]):
        out[n] = np.exp(z[n] - top)
        total += out[n]
    for n in range(z.shape[0]):
        out[n] /= total


@njit(cache=True)
def _head_pair(rho, out, first, spare_in, spare_out):  # pragma: no cover - compiled
    """Read heads ``first`` and ``first + 1`` of ``rho`` ``[R, N]`` and of ``out`` ``[R, N]``.

    The link loops visit each row once per pair of heads (one pass of the row for the
    default R = 2): a lone last head is paired with a zero head (``spare_in``, zeros) whose
    results go to ``spare_out`` (scratch).
    """
    if first + 1 < rho.shape[0]:
        return rho[first], rho[first + 1], out[first], out[first + 1]
    return rho[first], spare_in, out[first], spare_out


@njit(cache=True)
def _zero_sample(mem0, rw0):  # pragma: no cover - compiled
    """One sample of the zero state: memory ``[N, W]``, a slot vector ``[N]`` (usage,
    precedence, write weights), link ``[N, N]``, read weights ``[R, N]``."""
    slots, width, heads = mem0.shape[1], mem0.shape[2], rw0.shape[1]
    dtype = mem0.dtype
    return (
        np.zeros((slots, width), dtype=dtype),
        np.zeros(slots, dtype=dtype),
        np.zeros((slots, slots), dtype=dtype),
        np.zeros((heads, slots), dtype=dtype),
    )


@njit(cache=True)
def _sample(b, reset, zeros, mem0, usage0, link0, prec0, rw0, ww0):  # pragma: no cover
    """Sample ``b``'s state_{t−1} (M, u, L, p, w^r, w^w): the zero state where ``reset[b]``;
    a state array of one sample (a broadcast zero state) serves every ``b``."""
    if reset[b]:
        return zeros[0], zeros[1], zeros[2], zeros[1], zeros[3], zeros[1]
    return (
        mem0[b % mem0.shape[0]],
        usage0[b % usage0.shape[0]],
        link0[b % link0.shape[0]],
        prec0[b % prec0.shape[0]],
        rw0[b % rw0.shape[0]],
        ww0[b % ww0.shape[0]],
    )


@njit(cache=True, fastmath=_FAST)
def _forward(
    mem0, usage0, link0, prec0, rw0, ww0, reset,
    keys, strengths, wkey, wstrength, erase, wvec, free, gate_a, gate_w, modes, eps_,
    mem, usage, link, prec, rw, ww, reads,
    ubar, order, alloc, wcontent, wcos, norm0, wkey_norm, fwd, bwd, rcontent, rcos, norm, key_norm,
):  # pragma: no cover - compiled  # fmt: skip
    batch, heads = keys.shape[0], keys.shape[1]
    slots, width = mem0.shape[1], mem0.shape[2]
    # Constants of the arrays' dtype, so float32 data stay float32 (a Python number would
    # promote every expression it enters to float64).
    eps = eps_[0]
    zero = eps - eps
    one = eps / eps
    z = np.empty(slots, dtype=mem0.dtype)
    spare_in = np.zeros(slots, dtype=mem0.dtype)  # a zero read head (see _head_pair)
    spare_out = np.zeros(slots, dtype=mem0.dtype)
    zeros = _zero_sample(mem0, rw0)
    for b in range(batch):
        # A state array may hold one sample for the whole batch (a broadcast zero state);
        # a row flagged in ``reset`` reads the zero state (an episode start).
        m0, u0, l0, p0, r0, w0 = _sample(b, reset, zeros, mem0, usage0, link0, prec0, rw0, ww0)
        # retention ψ and usage u = ū ψ
        for n in range(slots):
            psi = one
            for r in range(heads):
                psi *= one - free[b, r] * r0[r, n]
            ub = u0[n] + w0[n] - u0[n] * w0[n]
            ubar[b, n] = ub
            usage[b, n] = ub * psi
        # allocation over the slots sorted by ascending usage (stable)
        order[b] = np.argsort(usage[b], kind="mergesort")
        before = one
        for j in range(slots):
            n = order[b, j]
            alloc[b, n] = (one - usage[b, n]) * before
            before *= usage[b, n]
        # write content on M_{t−1}
        sq = zero
        for k in range(width):
            sq += wkey[b, k] * wkey[b, k]
        wkey_norm[b] = np.sqrt(sq + eps)
        for n in range(slots):
            dot = zero
            sq = zero
            for k in range(width):
                dot += wkey[b, k] * m0[n, k]
                sq += m0[n, k] * m0[n, k]
            norm0[b, n] = np.sqrt(sq + eps)
            wcos[b, n] = dot / (wkey_norm[b] * norm0[b, n] + eps)
            z[n] = wstrength[b] * wcos[b, n]
        _softmax_into(z, wcontent[b])
        # write weighting, erase-then-add
        total_w = zero
        for n in range(slots):
            w = gate_w[b] * (gate_a[b] * alloc[b, n] + (one - gate_a[b]) * wcontent[b, n])
            ww[b, n] = w
            total_w += w
            for k in range(width):
                mem[b, n, k] = m0[n, k] + w * (wvec[b, k] - m0[n, k] * erase[b, k])
        # link L_t (zero diagonal), then f = L_t ρ and b = L_tᵀ ρ with ρ = w^r_{t−1}, row by
        # row: one pass over the row per pair of read heads (see _head_pair)
        w_t = ww[b]
        for r in range(heads):
            for n in range(slots):
                bwd[b, r, n] = zero
        for pair in range(0, heads, 2):
            rho_a, rho_b, bwd_a, bwd_b = _head_pair(r0, bwd[b], pair, spare_in, spare_out)
            for i in range(slots):
                wi = w_t[i]
                keep = one - wi
                row0 = l0[i]
                row = link[b, i]
                c_a = rho_a[i]
                c_b = rho_b[i]
                f_a = zero
                f_b = zero
                for j in range(slots):
                    v = row0[j] * (keep - w_t[j]) + wi * p0[j]
                    v = zero if j == i else v
                    row[j] = v
                    f_a += v * rho_a[j]
                    f_b += v * rho_b[j]
                    bwd_a[j] += v * c_a
                    bwd_b[j] += v * c_b
                fwd[b, pair, i] = f_a
                if pair + 1 < heads:
                    fwd[b, pair + 1, i] = f_b
        for n in range(slots):
            prec[b, n] = (one - total_w) * p0[n] + ww[b, n]
        # read content on M_t
        for n in range(slots):
            sq = zero
            for k in range(width):
                sq += mem[b, n, k] * mem[b, n, k]
            norm[b, n] = np.sqrt(sq + eps)
        for r in range(heads):
            sq = zero
            for k in range(width):
                sq += keys[b, r, k] * keys[b, r, k]
            key_norm[b, r] = np.sqrt(sq + eps)
            for n in range(slots):
                dot = zero
                for k in range(width):
                    dot += keys[b, r, k] * mem[b, n, k]
                rcos[b, r, n] = dot / (key_norm[b, r] * norm[b, n] + eps)
                z[n] = strengths[b, r] * rcos[b, r, n]
            _softmax_into(z, rcontent[b, r])
            # read weighting and read vector
            for n in range(slots):
                rw[b, r, n] = (
                    modes[b, r, 0] * bwd[b, r, n]
                    + modes[b, r, 1] * rcontent[b, r, n]
                    + modes[b, r, 2] * fwd[b, r, n]
                )
            for k in range(width):
                reads[b, r, k] = zero
            for n in range(slots):
                weight = rw[b, r, n]
                for k in range(width):
                    reads[b, r, k] += weight * mem[b, n, k]


@njit(cache=True, fastmath=_FAST)
def _content_backward(grad, content, cos, key, key_norm, strength, mem, norm, eps,
                      grad_key, grad_mem, grad_norm, to_memory):  # pragma: no cover  # fmt: skip
    """Backward of softmax(β cos(k, M[n])) for one key: returns ∂β, writes ∂k and, if
    ``to_memory``, adds into ∂M (the dot products) and ∂‖M[n]‖."""
    slots, width = mem.shape
    zero = eps - eps
    inner = zero
    for n in range(slots):
        inner += grad[n] * content[n]
    grad_strength = zero
    grad_key_norm = zero
    for k in range(width):
        grad_key[k] = zero
    for n in range(slots):
        gz = content[n] * (grad[n] - inner)
        grad_strength += gz * cos[n]
        gcos = gz * strength
        denom = key_norm * norm[n] + eps
        gdot = gcos / denom
        gdenom = -gcos * cos[n] / denom
        grad_key_norm += gdenom * norm[n]
        for k in range(width):
            grad_key[k] += gdot * mem[n, k]
        if to_memory:
            grad_norm[n] += gdenom * key_norm
            for k in range(width):
                grad_mem[n, k] += gdot * key[k]
    for k in range(width):
        grad_key[k] += grad_key_norm * key[k] / key_norm
    return grad_strength


@njit(cache=True, fastmath=_FAST)
def _backward(
    grad_reads,
    mem0, usage, link0, prec0, rw0, reset,
    keys, strengths, wkey, wstrength, erase, wvec, free, gate_a, gate_w, modes, eps_,
    mem, rw, ww,
    ubar, order, alloc, wcontent, wcos, norm0, wkey_norm, fwd, bwd, rcontent, rcos, norm, key_norm,
    g_keys, g_strengths, g_wkey, g_wstrength, g_erase, g_wvec, g_free, g_gate_a, g_gate_w, g_modes,
):  # pragma: no cover - compiled  # fmt: skip
    batch, heads = keys.shape[0], keys.shape[1]
    slots, width = mem0.shape[1], mem0.shape[2]
    dtype = mem0.dtype
    eps = eps_[0]
    zero = eps - eps
    one = eps / eps
    g_rw = np.empty((heads, slots), dtype=dtype)
    g_fwd = np.empty((heads, slots), dtype=dtype)
    g_bwd = np.empty((heads, slots), dtype=dtype)
    g_mem = np.empty((slots, width), dtype=dtype)
    g_norm = np.empty(slots, dtype=dtype)
    g_w = np.empty(slots, dtype=dtype)
    g_content = np.empty(slots, dtype=dtype)
    g_alloc = np.empty(slots, dtype=dtype)
    g_usage = np.empty(slots, dtype=dtype)
    before = np.empty(slots, dtype=dtype)
    spare_in = np.zeros(slots, dtype=dtype)  # a zero read head (see _head_pair)
    zeros = _zero_sample(mem0, rw0)
    for b in range(batch):
        m0, _, l0, p0, r0, _ = _sample(b, reset, zeros, mem0, usage, link0, prec0, rw0, usage)
        # reads r = w^r M_t
        for r in range(heads):
            for n in range(slots):
                acc = zero
                for k in range(width):
                    acc += grad_reads[b, r, k] * mem[b, n, k]
                g_rw[r, n] = acc
        for n in range(slots):
            g_norm[n] = zero
            for k in range(width):
                g_mem[n, k] = zero
            for r in range(heads):
                weight = rw[b, r, n]
                for k in range(width):
                    g_mem[n, k] += weight * grad_reads[b, r, k]
        # read modes, then the read content on M_t
        for r in range(heads):
            g0 = zero
            g1 = zero
            g2 = zero
            for n in range(slots):
                g0 += g_rw[r, n] * bwd[b, r, n]
                g1 += g_rw[r, n] * rcontent[b, r, n]
                g2 += g_rw[r, n] * fwd[b, r, n]
                g_content[n] = modes[b, r, 1] * g_rw[r, n]
                g_bwd[r, n] = modes[b, r, 0] * g_rw[r, n]
                g_fwd[r, n] = modes[b, r, 2] * g_rw[r, n]
            g_modes[b, r, 0] = g0
            g_modes[b, r, 1] = g1
            g_modes[b, r, 2] = g2
            g_strengths[b, r] = _content_backward(
                g_content, rcontent[b, r], rcos[b, r], keys[b, r], key_norm[b, r],
                strengths[b, r], mem[b], norm[b], eps, g_keys[b, r], g_mem, g_norm, True,
            )  # fmt: skip
        for n in range(slots):
            scale = g_norm[n] / norm[b, n]
            for k in range(width):
                g_mem[n, k] += scale * mem[b, n, k]
        # link, row by row: ∂L_t[i, j] = Σ_r ∂f_ri ρ_rj + ρ_ri ∂b_rj (i ≠ j), a sum taken
        # (it enters linearly) one pair of read heads per pass over the row
        for n in range(slots):
            g_w[n] = zero
        for pair in range(0, heads, 2):
            rho_a, rho_b, gb_a, gb_b = _head_pair(r0, g_bwd, pair, spare_in, spare_in)
            gf_a, gf_b = g_fwd[pair], (g_fwd[pair + 1] if pair + 1 < heads else spare_in)
            for i in range(slots):
                fa = gf_a[i]
                fb = gf_b[i]
                ra = rho_a[i]
                rb = rho_b[i]
                row0 = l0[i]
                acc = zero
                for j in range(slots):
                    g = fa * rho_a[j] + ra * gb_a[j] + fb * rho_b[j] + rb * gb_b[j]
                    g = zero if j == i else g
                    acc += g * (p0[j] - row0[j])
                    g_w[j] -= g * row0[j]
                g_w[i] += acc
        # erase-then-add
        for k in range(width):
            g_erase[b, k] = zero
            g_wvec[b, k] = zero
        for n in range(slots):
            acc = zero
            w = ww[b, n]
            for k in range(width):
                gm = g_mem[n, k]
                acc += gm * (wvec[b, k] - m0[n, k] * erase[b, k])
                g_erase[b, k] -= gm * m0[n, k] * w
                g_wvec[b, k] += gm * w
            g_w[n] += acc
        # write weighting
        ga = gate_a[b]
        gw = gate_w[b]
        acc_gw = zero
        acc_ga = zero
        for n in range(slots):
            acc_gw += g_w[n] * (ga * alloc[b, n] + (one - ga) * wcontent[b, n])
            acc_ga += g_w[n] * (alloc[b, n] - wcontent[b, n])
            g_alloc[n] = g_w[n] * gw * ga
            g_content[n] = g_w[n] * gw * (one - ga)
        g_gate_w[b] = acc_gw
        g_gate_a[b] = gw * acc_ga
        # write content on M_{t−1} (a constant: no gradient to it)
        g_wstrength[b] = _content_backward(
            g_content, wcontent[b], wcos[b], wkey[b], wkey_norm[b], wstrength[b],
            m0, norm0[b], eps, g_wkey[b], g_mem, g_norm, False,
        )  # fmt: skip
        # allocation, through the sorted usages
        prod = one
        for j in range(slots):
            before[j] = prod
            prod *= usage[b, order[b, j]]
        q = zero
        for j in range(slots - 1, -1, -1):
            n = order[b, j]
            g_usage[n] = before[j] * (q - g_alloc[n])
            q = g_alloc[n] * (one - usage[b, n]) + usage[b, n] * q
        # usage u = ū ψ, ψ = Π_r (1 − f_r w^r_{t−1,r})
        for r in range(heads):
            acc = zero
            for n in range(slots):
                others = one
                for s in range(heads):
                    if s != r:
                        others *= one - free[b, s] * r0[s, n]
                acc -= g_usage[n] * ubar[b, n] * r0[r, n] * others
            g_free[b, r] = acc


@njit(cache=True, fastmath=_FAST)
def _sigmoid(x, one):  # pragma: no cover - compiled
    return one / (one + np.exp(-x))


@njit(cache=True, fastmath=_FAST)
def _oneplus(x, one):  # pragma: no cover - compiled
    """1 + softplus(x), with torch's threshold (softplus(x) = x above 20)."""
    if x > 20:
        return one + x
    return one + np.log1p(np.exp(x))


@njit(cache=True, fastmath=_FAST)
def _oneplus_grad(x, one):  # pragma: no cover - compiled
    if x > 20:
        return one
    return _sigmoid(x, one)


@njit(cache=True)
def _offsets(heads, width):  # pragma: no cover - compiled
    """Where ξ's parts start: read strengths, write key (then its strength), erase (then the
    write vector), free gates (then the allocation and write gates), read modes."""
    o_beta = heads * width
    o_wkey = o_beta + heads
    o_erase = o_wkey + width + 1
    o_free = o_erase + 2 * width
    return o_beta, o_wkey, o_erase, o_free, o_free + heads + 2


@njit(cache=True, fastmath=_FAST)
def _interface(xi, heads, width, one):  # pragma: no cover - compiled
    """Split ξ ``[B, R·W + 3W + 5R + 3]`` into its parts with their nonlinearities.

    Order as :meth:`DNCMemory.interface`: read keys, read strengths (oneplus), write key,
    write strength (oneplus), erase (sigmoid), write vector, free gates (sigmoid),
    allocation gate, write gate (sigmoid), read modes (softmax over 3 per head).
    """
    batch = xi.shape[0]
    dtype = xi.dtype
    keys = np.empty((batch, heads, width), dtype=dtype)
    strengths = np.empty((batch, heads), dtype=dtype)
    wkey = np.empty((batch, width), dtype=dtype)
    wstrength = np.empty(batch, dtype=dtype)
    erase = np.empty((batch, width), dtype=dtype)
    wvec = np.empty((batch, width), dtype=dtype)
    free = np.empty((batch, heads), dtype=dtype)
    gate_a = np.empty(batch, dtype=dtype)
    gate_w = np.empty(batch, dtype=dtype)
    modes = np.empty((batch, heads, 3), dtype=dtype)
    o_beta, o_wkey, o_erase, o_free, o_modes = _offsets(heads, width)
    for b in range(batch):
        x = xi[b]
        for r in range(heads):
            for k in range(width):
                keys[b, r, k] = x[r * width + k]
            strengths[b, r] = _oneplus(x[o_beta + r], one)
            free[b, r] = _sigmoid(x[o_free + r], one)
            top = max(x[o_modes + 3 * r], x[o_modes + 3 * r + 1], x[o_modes + 3 * r + 2])
            total = top - top
            for m in range(3):
                modes[b, r, m] = np.exp(x[o_modes + 3 * r + m] - top)
                total += modes[b, r, m]
            for m in range(3):
                modes[b, r, m] /= total
        for k in range(width):
            wkey[b, k] = x[o_wkey + k]
            erase[b, k] = _sigmoid(x[o_erase + k], one)
            wvec[b, k] = x[o_erase + width + k]
        wstrength[b] = _oneplus(x[o_wkey + width], one)
        gate_a[b] = _sigmoid(x[o_free + heads], one)
        gate_w[b] = _sigmoid(x[o_free + heads + 1], one)
    return keys, strengths, wkey, wstrength, erase, wvec, free, gate_a, gate_w, modes


@njit(cache=True, fastmath=_FAST)
def _interface_backward(
    xi, strengths, erase, free, gate_a, gate_w, modes, one,
    g_keys, g_strengths, g_wkey, g_wstrength, g_erase, g_wvec, g_free, g_gate_a, g_gate_w, g_modes,
    g_xi,
):  # pragma: no cover - compiled  # fmt: skip
    """∂ξ from the parts' gradients, through the nonlinearities of :func:`_interface`."""
    batch, heads, width = g_keys.shape
    o_beta, o_wkey, o_erase, o_free, o_modes = _offsets(heads, width)
    for b in range(batch):
        x = xi[b]
        g = g_xi[b]
        for r in range(heads):
            for k in range(width):
                g[r * width + k] = g_keys[b, r, k]
            g[o_beta + r] = g_strengths[b, r] * _oneplus_grad(x[o_beta + r], one)
            f = free[b, r]
            g[o_free + r] = g_free[b, r] * f * (one - f)
            inner = modes[b, r, 0] * g_modes[b, r, 0]
            inner += modes[b, r, 1] * g_modes[b, r, 1] + modes[b, r, 2] * g_modes[b, r, 2]
            for m in range(3):
                g[o_modes + 3 * r + m] = modes[b, r, m] * (g_modes[b, r, m] - inner)
        for k in range(width):
            g[o_wkey + k] = g_wkey[b, k]
            e = erase[b, k]
            g[o_erase + k] = g_erase[b, k] * e * (one - e)
            g[o_erase + width + k] = g_wvec[b, k]
        g[o_wkey + width] = g_wstrength[b] * _oneplus_grad(x[o_wkey + width], one)
        ga = gate_a[b]
        gw = gate_w[b]
        g[o_free + heads] = g_gate_a[b] * ga * (one - ga)
        g[o_free + heads + 1] = g_gate_w[b] * gw * (one - gw)


@njit(cache=True)
def _step_forward(xi, mem0, usage0, link0, prec0, rw0, ww0, reset, eps_,
                  mem, usage, link, prec, rw, ww, reads):  # pragma: no cover  # fmt: skip
    """ξ and state_{t−1} → state_t (into the given arrays); returns what backward needs.

    ``reset [B]`` bool: the samples whose state_{t−1} is read as the zero state.
    """
    batch, heads = xi.shape[0], rw0.shape[1]
    slots, width = mem0.shape[1], mem0.shape[2]
    dtype = xi.dtype
    parts = _interface(xi, heads, width, eps_[0] / eps_[0])
    saved = (
        np.empty((batch, slots), dtype=dtype),  # ū
        np.empty((batch, slots), dtype=np.int64),  # the sort order φ
        np.empty((batch, slots), dtype=dtype),  # allocation a
        np.empty((batch, slots), dtype=dtype),  # write content c^w
        np.empty((batch, slots), dtype=dtype),  # its cosine similarities
        np.empty((batch, slots), dtype=dtype),  # ‖M_{t−1}[n]‖
        np.empty(batch, dtype=dtype),  # ‖k^w‖
        np.empty((batch, heads, slots), dtype=dtype),  # forward weighting f
        np.empty((batch, heads, slots), dtype=dtype),  # backward weighting b
        np.empty((batch, heads, slots), dtype=dtype),  # read content c^r
        np.empty((batch, heads, slots), dtype=dtype),  # its cosine similarities
        np.empty((batch, slots), dtype=dtype),  # ‖M_t[n]‖
        np.empty((batch, heads), dtype=dtype),  # ‖k^r‖
    )
    _forward(
        mem0, usage0, link0, prec0, rw0, ww0, reset, *parts, eps_,
        mem, usage, link, prec, rw, ww, reads, *saved,
    )  # fmt: skip
    return parts, saved


@njit(cache=True)
def _step_backward(grad_reads, xi, mem0, usage, link0, prec0, rw0, reset, eps_, mem, rw, ww,
                   parts, saved, g_xi):  # pragma: no cover  # fmt: skip
    """∂ℓ/∂r → ∂ℓ/∂ξ, written into ``g_xi``."""
    grads = (
        np.empty_like(parts[0]), np.empty_like(parts[1]), np.empty_like(parts[2]),
        np.empty_like(parts[3]), np.empty_like(parts[4]), np.empty_like(parts[5]),
        np.empty_like(parts[6]), np.empty_like(parts[7]), np.empty_like(parts[8]),
        np.empty_like(parts[9]),
    )  # fmt: skip
    _backward(
        grad_reads, mem0, usage, link0, prec0, rw0, reset, *parts, eps_, mem, rw, ww, *saved,
        *grads,
    )  # fmt: skip
    strengths, erase, free, gate_a, gate_w, modes = (
        parts[1], parts[4], parts[6], parts[7], parts[8], parts[9]
    )  # fmt: skip
    one = eps_[0] / eps_[0]
    _interface_backward(xi, strengths, erase, free, gate_a, gate_w, modes, one, *grads, g_xi)


def _np(x: torch.Tensor) -> np.ndarray:
    return (x.detach() if x.requires_grad else x).numpy()


_EPS: dict[tuple[float, torch.dtype], np.ndarray] = {}  # ε as a 1-array per dtype (read only)


def _eps_array(eps: float, dtype: torch.dtype) -> np.ndarray:
    array = _EPS.get((eps, dtype))
    if array is None:
        array = _EPS.setdefault((eps, dtype), np.full(1, eps, dtype=_NP_DTYPES[dtype]))
    return array


def _one_or_all(x: torch.Tensor) -> torch.Tensor:
    """``x`` contiguous; ``x[:1]`` if ``x`` repeats one sample along the batch (stride 0)."""
    if x.shape[0] > 1 and x.stride(0) == 0:
        x = x[:1]
    return x.contiguous()


def _run_forward(eps, state, dest, xi, reset):
    """The compiled forward pass: (read vectors ``[B, R, W]``, the arguments
    ``_step_backward`` takes after ∂ℓ/∂r, its first array being ξ).

    ``state`` and ``dest`` are the six tensors of ``_STATE`` (``dest`` receives state_t);
    ``reset`` a bool array ``[B]`` (the rows that start from the zero state).
    """
    batch, heads, width = xi.shape[0], state[4].shape[1], state[0].shape[2]
    reads = xi.new_empty(batch, heads, width)
    saved = _forward_arrays(
        _eps_array(eps, xi.dtype),
        tuple(_np(t) for t in state),
        tuple(_np(t) for t in dest),
        _np(xi),
        reset,
        _np(reads),
    )
    return reads, saved


def _forward_arrays(eps, state, dest, xi, reset, reads):
    """:func:`_run_forward` on numpy arrays (``reads`` receives r_t); returns the arguments
    of ``_step_backward`` after ∂ℓ/∂r.

    Numpy arrays, not tensors, are kept: the state and ``dest`` may be time slices of
    buffers whose other slices are written later (which bumps the shared version counter);
    these slices themselves are never written again.
    """
    mem0, usage0, link0, prec0, rw0, ww0 = state
    mem, usage, link, prec, rw, ww = dest
    parts, saved = _step_forward(xi, mem0, usage0, link0, prec0, rw0, ww0, reset, eps,
                                 mem, usage, link, prec, rw, ww, reads)  # fmt: skip
    return (xi, mem0, usage, link0, prec0, rw0, reset, eps, mem, rw, ww, parts, saved)


class WindowSteps:
    """The compiled memory steps of one ``[B, T]`` window, for a caller running its own
    backward pass (the DNC's training window): state_t goes into ``[T, B, ...]`` buffers.

    ``state``: the window-start state (the six tensors of :data:`_STATE`, detached, a
    sample broadcast over the batch allowed); ``buffers``: contiguous ``[T, B, ...]``
    destinations of the same entries; ``reads``: contiguous ``[T, B, R, W]`` for r_t;
    ``resets``: ``[T, B]`` bool array, the rows read as the zero state at each step.
    Step t reads step t − 1's slices. The arrays are taken once per window, so a step
    costs the compiled pass and little else (no per-step tensor checks or allocations).
    """

    def __init__(self, state, buffers, reads, resets, eps: float) -> None:
        start = [_one_or_all(state[k]) for k in _STATE]
        start[5] = start[5][:, 0]
        dest = [buffers[k].numpy() for k in _STATE]
        dest[5] = dest[5][:, :, 0]
        self._start = tuple(_np(t) for t in start)
        self._dest = dest
        self._reads = reads.numpy()
        self._resets = resets
        self._eps = _eps_array(eps, reads.dtype)
        self._saved: list[tuple] = []

    def forward(self, t: int, xi: torch.Tensor) -> None:
        """Step ``t`` (steps run in order) from ξ_t ``[B, I]``; r_t lands in ``reads[t]``."""
        state = self._start if t == 0 else tuple(d[t - 1] for d in self._dest)
        dest = tuple(d[t] for d in self._dest)
        xi_np = _np(xi.detach().contiguous())
        self._saved.append(
            _forward_arrays(self._eps, state, dest, xi_np, self._resets[t], self._reads[t])
        )

    def backward(self, grad_reads: torch.Tensor) -> torch.Tensor:
        """∂ℓ/∂ξ ``[T, B, I]`` from ∂ℓ/∂r ``[T, B, R, W]`` for every step run."""
        grads = _np(grad_reads.contiguous())
        first = self._saved[0][0]
        g_xi = np.empty((len(self._saved), *first.shape), dtype=first.dtype)
        for t, saved in enumerate(self._saved):
            _step_backward(grads[t], *saved, g_xi[t])
        return torch.from_numpy(g_xi)


class _MemoryStep(torch.autograd.Function):
    """ξ ``[B, I]`` → read vectors ``[B, R, W]``; the rest of state_t is written into ``dest``."""

    @staticmethod
    def forward(ctx, eps, state, dest, reset, xi):
        reads, ctx.arrays = _run_forward(eps, state, dest, xi, reset)  # not save_for_backward
        ctx.set_materialize_grads(False)
        return reads

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_reads):
        xi = torch.from_numpy(ctx.arrays[0])
        if grad_reads is None:
            return None, None, None, None, torch.zeros_like(xi)
        g_xi = torch.empty_like(xi)
        _step_backward(_np(grad_reads.contiguous()), *ctx.arrays, _np(g_xi))
        return None, None, None, None, g_xi


_STATE = ("memory", "usage", "link", "precedence", "read_weights", "write_weights")
_NO_RESET: dict[int, np.ndarray] = {}  # all-False flags per batch size (never written)


def supports(xi: torch.Tensor, state: Mapping[str, torch.Tensor]) -> bool:
    """Whether :func:`memory_step` can run: CPU float32/float64 tensors, a detached state."""
    if xi.device.type != "cpu" or xi.dtype not in _DTYPES:
        return False
    tensors = [state[k] for k in _STATE]
    if any(t.requires_grad for t in tensors):
        return False
    return all(t.device == xi.device and t.dtype == xi.dtype for t in tensors)


def memory_step(
    xi: torch.Tensor,
    state: Mapping[str, torch.Tensor],
    eps: float,
    out: Mapping[str, torch.Tensor] | None = None,
    reset: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """:meth:`DNCMemory.truncated_step` on the CPU: ξ ``[B, I]`` and the detached state_{t−1}.

    ``out`` optional destinations of state_t (contiguous ones are written directly and
    returned). ``reset`` optional ``[B]`` bool: the rows whose state_{t−1} is read as the
    zero state (their entries of ``state`` are not read), as if zeroed there first.
    Returns the state_t dict; every entry but ``"read_vectors"`` is detached.
    """
    state_tensors, new, dest, xi, flags = _prepare(xi, state, out, reset)
    if torch.is_grad_enabled() and xi.requires_grad:
        new["read_vectors"] = _MemoryStep.apply(eps, tuple(state_tensors), tuple(dest), flags, xi)
    else:
        # Nothing to differentiate (acting under no_grad, or a constant ξ): the same compiled
        # pass, without the autograd node and the arrays it keeps for backward.
        new["read_vectors"] = _run_forward(eps, state_tensors, dest, xi, flags)[0]
    _copy_out(new, out)
    return new


def _copy_out(new: dict, out: Mapping[str, torch.Tensor] | None) -> None:
    for key, given in (out or {}).items():
        if given is not new[key]:
            given.copy_(new[key].detach())


def _prepare(xi, state, out, reset):
    """memory_step's inputs as the compiled pass takes them: (state tensors, the state_t
    dict with its destinations, those destinations, ξ contiguous, the reset flags)."""
    # Contiguous arrays only: the compiled loops then index with unit strides and vectorise
    # (a copy only for a time slice of a [B, T, ...] input). A state broadcast from one
    # sample (the zero state after a reset) is passed as that one sample.
    state_tensors = [_one_or_all(state[k]) for k in _STATE]
    state_tensors[5] = state_tensors[5][:, 0]
    out = {} if out is None else out
    new = {}
    for key in _STATE:
        given = out.get(key)
        ref = state[key]
        usable = (
            given is not None
            and given.is_contiguous()
            and given.shape == ref.shape
            and given.dtype == ref.dtype
            and given.device == ref.device
        )
        new[key] = given if usable else torch.empty(ref.shape, dtype=ref.dtype, device=ref.device)
    dest = [new[k] for k in _STATE]
    dest[5] = dest[5][:, 0]
    xi = xi.contiguous()
    if reset is None:
        flags = _NO_RESET.get(xi.shape[0])
        if flags is None:
            flags = _NO_RESET.setdefault(xi.shape[0], np.zeros(xi.shape[0], dtype=np.bool_))
    else:
        flags = reset.detach().reshape(xi.shape[0]).to(torch.bool).contiguous().numpy()
    return state_tensors, new, dest, xi, flags
