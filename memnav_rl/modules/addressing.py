"""DNC memory addressing: one function per equation of Graves et al. (2016), Methods.

Every function is batch-first and pure (no state, no parameters), so each formula can be
tested on its own. Symbols follow the paper: N slots (``memory_size``), W word size,
R read heads, one write head. Shapes use ``B`` for the (flattened) batch.

- content addressing  C(M, k, β)[i] = softmax_i(β · cos(k, M[i]))        :func:`content_weights`
- retention           ψ_t = Π_r (1 − f^r_t w^{r,r}_{t−1})                 :func:`retention`
- usage               u_t = (u_{t−1} + w^w_{t−1} − u_{t−1}∘w^w_{t−1})∘ψ_t  :func:`usage`
- allocation          a_t[φ_j] = (1 − u_t[φ_j]) Π_{i<j} u_t[φ_i]           :func:`allocation`
- write weighting     w^w_t = g^w (g^a a_t + (1 − g^a) c^w_t)              :func:`write_weighting`
- memory update       M_t = M_{t−1}∘(1 − w^w eᵀ) + w^w vᵀ                  :func:`erase_and_add`
- temporal link       L_t[i,j] = (1 − w[i] − w[j]) L_{t−1}[i,j] + w[i] p_{t−1}[j], L_t[i,i] = 0
                                                                          :func:`temporal_link`
- precedence          p_t = (1 − Σ_i w^w_t[i]) p_{t−1} + w^w_t               :func:`precedence`
- forward / backward  f^r_t = L_t w^r_{t−1},  b^r_t = L_tᵀ w^r_{t−1}         :func:`directional_weights`
- read weighting      w^r_t = π[0] b + π[1] c + π[2] f                      :func:`read_weighting`
- read vectors        r_t = M_tᵀ w^r_t                                       :func:`read_vectors`

Fused forms for a detached M_{t−1}, L_{t−1}, p_{t−1}, w^r_{t−1} (same values, gradients
computed analytically), at the end of the module: :func:`link_and_directional` (L_t, f, b),
:func:`write_and_read_content` (M_t and the read content weights), :func:`read_vectors_written`
(r_t). Their autograd functions, the backward passes written out from the equations, are in
the private sibling :mod:`memnav_rl.modules._addressing_fused`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from memnav_rl.modules._addressing_fused import (
    _LinkAndDirectional,
    _ReadFromWritten,
    _WriteAndContent,
)

EPSILON = 1e-6
"""Small constant added inside the square root of the norms and to the cosine denominator."""


def oneplus(x: torch.Tensor) -> torch.Tensor:
    """Map to ``[1, ∞)``: ``oneplus(x) = 1 + softplus(x)``, used for key strengths β.

    >>> float(oneplus(torch.tensor(0.0)))  # 1 + log 2
    1.6931471824645996
    """
    return 1.0 + F.softplus(x)


def _norms(x: torch.Tensor, eps: float) -> torch.Tensor:
    """Euclidean norms over the last dim, ``sqrt(Σ x² + eps)``: finite gradient at x = 0."""
    return torch.sqrt((x * x).sum(-1) + eps)


def content_weights(
    memory: torch.Tensor, keys: torch.Tensor, strengths: torch.Tensor, eps: float = EPSILON
) -> torch.Tensor:
    """Content-based addressing C(M, k, β): softmax over slots of β times cosine similarity.

    The epsilon sits inside each norm's square root and in the denominator, so an all-zero
    memory (or key) gives similarity 0, uniform weights and finite gradients.

    Args:
        memory: M, ``[B, N, W]``.
        keys: k, ``[B, H, W]`` (one key per head).
        strengths: β ≥ 1, ``[B, H]``.
        eps: the epsilon.

    Returns:
        ``[B, H, N]``, each row a distribution over the N slots.

    >>> m = torch.zeros(1, 4, 3)
    >>> content_weights(m, torch.ones(1, 1, 3), torch.ones(1, 1))
    tensor([[[0.2500, 0.2500, 0.2500, 0.2500]]])
    """
    dot = torch.bmm(keys, memory.transpose(1, 2))  # [B, H, N]
    if memory.requires_grad:
        memory_norms = _norms(memory, eps)
    else:  # no [B, N, W] temporary for a memory that needs no gradient
        memory_norms = torch.sqrt(torch.linalg.vector_norm(memory, dim=-1).square_() + eps)
    denom = _norms(keys, eps).unsqueeze(-1) * memory_norms.unsqueeze(-2) + eps
    similarity = dot / denom
    return torch.softmax(similarity * strengths.unsqueeze(-1), dim=-1)


def retention(free_gates: torch.Tensor, prev_read_weights: torch.Tensor) -> torch.Tensor:
    """Memory retention vector ψ_t = Π_r (1 − f^r_t w^{r,r}_{t−1}).

    Args:
        free_gates: f_t ∈ [0, 1], ``[B, R]``.
        prev_read_weights: w^r_{t−1}, ``[B, R, N]``.

    Returns:
        ψ_t ∈ [0, 1], ``[B, N]``.

    >>> retention(torch.ones(1, 1), torch.tensor([[[1.0, 0.0]]]))
    tensor([[0., 1.]])
    """
    return torch.prod(1.0 - free_gates.unsqueeze(-1) * prev_read_weights, dim=1)


def usage(
    prev_usage: torch.Tensor, prev_write_weights: torch.Tensor, psi: torch.Tensor
) -> torch.Tensor:
    """Usage u_t = (u_{t−1} + w^w_{t−1} − u_{t−1}∘w^w_{t−1}) ∘ ψ_t.

    Args:
        prev_usage: u_{t−1} ∈ [0, 1], ``[B, N]``.
        prev_write_weights: w^w_{t−1}, ``[B, N]`` (the single write head).
        psi: retention ψ_t, ``[B, N]``.

    Returns:
        u_t ∈ [0, 1], ``[B, N]``.

    >>> usage(torch.tensor([[0.5, 0.0]]), torch.tensor([[0.5, 1.0]]), torch.ones(1, 2))
    tensor([[0.7500, 1.0000]])
    """
    return (prev_usage + prev_write_weights - prev_usage * prev_write_weights) * psi


def allocation(u: torch.Tensor) -> torch.Tensor:
    """Sort-based allocation weighting a_t[φ_j] = (1 − u_t[φ_j]) Π_{i<j} u_t[φ_i].

    φ sorts the slots by ascending usage (a stable sort, so ties go to the lower index).
    Gradients flow through the sorted usages and the products; as in the paper, the
    discontinuities where the sort order changes are ignored. Batched with one sort, one
    cumulative product and one scatter; no Python loop.

    Args:
        u: usage u_t ∈ [0, 1], ``[B, N]``.

    Returns:
        a_t ≥ 0 with Σ a_t ≤ 1, ``[B, N]``; 0 where every slot is fully used.

    >>> allocation(torch.tensor([[1.0, 0.0, 0.5]]))
    tensor([[0., 1., 0.]])
    >>> allocation(torch.tensor([[0.5, 1.0, 0.25]]))
    tensor([[0.1250, 0.0000, 0.7500]])
    """
    sorted_u, phi = torch.sort(u, dim=-1, stable=True)
    # Exclusive cumulative product: Π_{i<j} of the sorted usages.
    ones = torch.ones_like(sorted_u[..., :1])
    prod_before = torch.cumprod(torch.cat([ones, sorted_u[..., :-1]], dim=-1), dim=-1)
    sorted_a = (1.0 - sorted_u) * prod_before
    return torch.zeros_like(u).scatter(-1, phi, sorted_a)


def write_weighting(
    alloc: torch.Tensor,
    write_content: torch.Tensor,
    allocation_gate: torch.Tensor,
    write_gate: torch.Tensor,
) -> torch.Tensor:
    """Write weighting w^w_t = g^w (g^a a_t + (1 − g^a) c^w_t).

    Args:
        alloc: a_t, ``[B, N]``.
        write_content: c^w_t = C(M_{t−1}, k^w, β^w), ``[B, N]``.
        allocation_gate: g^a ∈ [0, 1], ``[B, 1]``.
        write_gate: g^w ∈ [0, 1], ``[B, 1]``.

    Returns:
        w^w_t, ``[B, N]``, summing to ≤ 1.

    >>> write_weighting(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]]),
    ...                 torch.tensor([[0.25]]), torch.tensor([[0.5]]))
    tensor([[0.1250, 0.3750]])
    """
    return write_gate * (allocation_gate * alloc + (1.0 - allocation_gate) * write_content)


def erase_and_add(
    memory: torch.Tensor, w: torch.Tensor, erase: torch.Tensor, write_vector: torch.Tensor
) -> torch.Tensor:
    """Memory update M_t = M_{t−1} ∘ (1 − w^w eᵀ) + w^w vᵀ (erase, then add).

    Args:
        memory: M_{t−1}, ``[B, N, W]``.
        w: write weighting w^w_t, ``[B, N]``.
        erase: e_t ∈ [0, 1], ``[B, W]``.
        write_vector: v_t, ``[B, W]``.

    Returns:
        M_t, ``[B, N, W]``.

    >>> m = torch.ones(1, 2, 2)
    >>> erase_and_add(m, torch.tensor([[1.0, 0.0]]), torch.tensor([[1.0, 0.0]]),
    ...               torch.tensor([[5.0, 5.0]]))
    tensor([[[5., 6.],
             [1., 1.]]])
    """
    w_col = w.unsqueeze(-1)
    return memory * (1.0 - w_col * erase.unsqueeze(-2)) + w_col * write_vector.unsqueeze(-2)


def temporal_link(
    prev_link: torch.Tensor,
    w: torch.Tensor,
    prev_precedence: torch.Tensor,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Temporal link matrix L_t[i, j] = (1 − w[i] − w[j]) L_{t−1}[i, j] + w[i] p_{t−1}[j].

    L_t[i, j] is how much slot i was written right after slot j. The diagonal is set to
    exactly 0.

    Args:
        prev_link: L_{t−1} ∈ [0, 1], ``[B, N, N]``.
        w: write weighting w^w_t, ``[B, N]``.
        prev_precedence: p_{t−1}, ``[B, N]``.
        out: optional ``[B, N, N]`` tensor (any strides, not overlapping ``prev_link``) to
            write L_t into, e.g. a time slice of a preallocated ``[B, T, N, N]`` buffer.
            Not differentiable; use it under ``torch.no_grad()``.

    Returns:
        L_t, ``[B, N, N]`` (``out`` if given).

    >>> temporal_link(torch.zeros(1, 2, 2), torch.tensor([[0.0, 1.0]]),
    ...               torch.tensor([[1.0, 0.0]]))
    tensor([[[0., 0.],
             [1., 0.]]])
    """
    w_i = w.unsqueeze(-1)
    # One [B, N, N] result, then in-place updates: a second large temporary such as the
    # full (1 − w[i] − w[j]) matrix costs far more than its flops.
    if out is None:
        link = prev_link * (1.0 - w_i)
    else:
        link = torch.mul(prev_link, 1.0 - w_i, out=out)
    link.addcmul_(prev_link, w.unsqueeze(-2), value=-1.0)
    link.addcmul_(w_i, prev_precedence.unsqueeze(-2))
    link.diagonal(dim1=-2, dim2=-1).zero_()
    return link


def precedence(prev_precedence: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Precedence weighting p_t = (1 − Σ_i w^w_t[i]) p_{t−1} + w^w_t.

    Args:
        prev_precedence: p_{t−1}, ``[B, N]``.
        w: write weighting w^w_t, ``[B, N]``.

    Returns:
        p_t, ``[B, N]``, summing to ≤ 1.

    >>> precedence(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 0.5]]))
    tensor([[0.5000, 0.5000]])
    """
    return (1.0 - w.sum(-1, keepdim=True)) * prev_precedence + w


def directional_weights(
    prev_link: torch.Tensor,
    w: torch.Tensor,
    prev_precedence: torch.Tensor,
    prev_read_weights: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward and backward weightings f = L_t w^r_{t−1}, b = L_tᵀ w^r_{t−1}, from L_{t−1}.

    Expanding :func:`temporal_link` gives both products from the *previous* link matrix
    with two batched matrix products, without forming L_t, so no gradient has to flow
    through L_t and the backward pass needs no ``[B, N, N]`` temporaries. With ρ = w^r_{t−1} of one head and d_i = L_{t−1}[i, i]:

        f_i = (1 − w_i)(L_{t−1} ρ)_i − (L_{t−1}(w∘ρ))_i + w_i (p_{t−1}·ρ) − ((1 − 2w_i) d_i + w_i p_i) ρ_i
        b_j = (1 − w_j)(L_{t−1}ᵀ ρ)_j − (L_{t−1}ᵀ(w∘ρ))_j + p_j (w·ρ) − ((1 − 2w_j) d_j + w_j p_j) ρ_j

    Equal to ``temporal_link(...) @ ρ`` and ``temporal_link(...)ᵀ @ ρ``.

    Args:
        prev_link: L_{t−1}, ``[B, N, N]``.
        w: write weighting w^w_t, ``[B, N]``.
        prev_precedence: p_{t−1}, ``[B, N]``.
        prev_read_weights: w^r_{t−1}, ``[B, R, N]``.

    Returns:
        ``(forward, backward)``, each ``[B, R, N]``.

    >>> link = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])  # slot 1 written after slot 0
    >>> f, b = directional_weights(link, torch.zeros(1, 2), torch.zeros(1, 2),
    ...                            torch.tensor([[[1.0, 0.0]]]))
    >>> f, b
    (tensor([[[0., 1.]]]), tensor([[[0., 0.]]]))
    """
    rho = prev_read_weights
    num_reads = rho.shape[1]
    w_row = w.unsqueeze(1)  # [B, 1, N]
    p_row = prev_precedence.unsqueeze(1)
    # Both directions need L_{t−1} applied to ρ and w∘ρ (since (1 − w)∘ρ = ρ − w∘ρ):
    # rows of [ρ; w∘ρ]·L_{t−1}ᵀ give the forward sums, rows of [ρ; w∘ρ]·L_{t−1} the backward.
    x = torch.cat([rho, w_row * rho], dim=1)
    fwd = torch.bmm(x, prev_link.transpose(1, 2))
    bwd = torch.bmm(x, prev_link)
    l_rho, l_wrho = fwd[:, :num_reads], fwd[:, num_reads:]
    lt_rho, lt_wrho = bwd[:, :num_reads], bwd[:, num_reads:]
    diag = torch.diagonal(prev_link, dim1=-2, dim2=-1).unsqueeze(1)
    self_loop = ((1.0 - 2.0 * w_row) * diag + w_row * p_row) * rho
    p_dot = (p_row * rho).sum(-1, keepdim=True)  # [B, R, 1]
    w_dot = (w_row * rho).sum(-1, keepdim=True)
    forward = (1.0 - w_row) * l_rho - l_wrho + w_row * p_dot - self_loop
    backward = (1.0 - w_row) * lt_rho - lt_wrho + p_row * w_dot - self_loop
    return forward, backward


def read_weighting(
    backward: torch.Tensor, content: torch.Tensor, forward: torch.Tensor, modes: torch.Tensor
) -> torch.Tensor:
    """Read weighting w^r_t = π[0] b + π[1] c + π[2] f per head.

    Args:
        backward: b_t, ``[B, R, N]``.
        content: c^r_t, ``[B, R, N]``.
        forward: f_t, ``[B, R, N]``.
        modes: π_t, a softmax over (backward, content, forward), ``[B, R, 3]``.

    Returns:
        w^r_t, ``[B, R, N]``; each head sums to ≤ 1.

    >>> one = torch.ones(1, 1, 1)
    >>> read_weighting(one, 2 * one, 3 * one, torch.tensor([[[0.5, 0.25, 0.25]]]))
    tensor([[[1.7500]]])
    """
    return modes[..., 0:1] * backward + modes[..., 1:2] * content + modes[..., 2:3] * forward


def read_vectors(memory: torch.Tensor, read_weights: torch.Tensor) -> torch.Tensor:
    """Read vectors r^i_t = M_tᵀ w^{r,i}_t.

    Args:
        memory: M_t, ``[B, N, W]``.
        read_weights: w^r_t, ``[B, R, N]``.

    Returns:
        ``[B, R, W]``.

    >>> read_vectors(torch.eye(2).unsqueeze(0), torch.tensor([[[0.25, 0.75]]]))
    tensor([[[0.2500, 0.7500]]])
    """
    return torch.bmm(read_weights, memory)


# Fused forms: the values of the equations above for a detached M_{t−1}, L_{t−1}, p_{t−1},
# w^r_{t−1}, with the backward pass written out (the autograd functions are in
# memnav_rl.modules._addressing_fused). The DNC's step takes them where no gradient
# crosses the step boundary: one node for several equations, no [B, N, N] temporaries.


def link_and_directional(
    prev_link: torch.Tensor,
    w: torch.Tensor,
    prev_precedence: torch.Tensor,
    prev_read_weights: torch.Tensor,
    out: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """L_t (:func:`temporal_link`) and f = L_t w^r_{t−1}, b = L_tᵀ w^r_{t−1} in one pass.

    For the detached-memory case: L_{t−1}, p_{t−1} and w^r_{t−1} must not require grad
    (``ValueError`` otherwise). The gradient of f and b w.r.t. the write weighting w^w_t is
    exact (the expansion of :func:`directional_weights`, done analytically in the backward
    pass); L_t itself carries no gradient. L_t is written straight into ``out`` when given;
    per step the link is updated in three passes and multiplied by twice forward, and
    L_{t−1} is multiplied by twice backward, with no ``[B, N, N]`` temporary.

    Args:
        prev_link: L_{t−1}, ``[B, N, N]``.
        w: write weighting w^w_t, ``[B, N]``.
        prev_precedence: p_{t−1}, ``[B, N]``.
        prev_read_weights: w^r_{t−1}, ``[B, R, N]``.
        out: optional ``[B, N, N]`` destination of L_t (see :func:`temporal_link`).

    Returns:
        ``(link, forward, backward)``: L_t ``[B, N, N]`` and f, b ``[B, R, N]``.

    >>> link = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])  # slot 1 written after slot 0
    >>> new, f, b = link_and_directional(link, torch.zeros(1, 2), torch.zeros(1, 2),
    ...                                  torch.tensor([[[1.0, 0.0]]]))
    >>> f, b
    (tensor([[[0., 1.]]]), tensor([[[0., 0.]]]))
    """
    for name, value in (
        ("prev_link", prev_link),
        ("prev_precedence", prev_precedence),
        ("prev_read_weights", prev_read_weights),
    ):
        if value.requires_grad:
            raise ValueError(
                f"link_and_directional needs a detached {name} (got one that requires grad); "
                "use temporal_link and directional_weights to differentiate through it"
            )
    link = torch.empty_like(prev_link) if out is None else out
    with torch.no_grad():  # L_t carries no gradient (the reads of this step use L_{t−1})
        temporal_link(prev_link, w, prev_precedence, out=link)
    forward, backward = _LinkAndDirectional.apply(
        w, prev_link, prev_precedence, prev_read_weights.contiguous(), link
    )
    return link, forward, backward


def write_and_read_content(
    memory: torch.Tensor,
    w: torch.Tensor,
    erase: torch.Tensor,
    write_vector: torch.Tensor,
    keys: torch.Tensor,
    strengths: torch.Tensor,
    eps: float | torch.Tensor = EPSILON,
) -> tuple[torch.Tensor, torch.Tensor]:
    """M_t (:func:`erase_and_add`) and the read content weights C(M_t, k, β), M_{t−1} detached.

    Same values as ``erase_and_add`` then ``content_weights``; the backward pass sends the
    gradients of M_t's uses straight to w^w_t, e_t, v_t and the keys, without building
    ``[B, N, W]`` gradients of M_t step by step. ``memory`` must not require grad.

    Args:
        memory: M_{t−1}, ``[B, N, W]`` (detached).
        w: write weighting w^w_t, ``[B, N]``.
        erase: e_t, ``[B, W]``.
        write_vector: v_t, ``[B, W]``.
        keys: read keys, ``[B, R, W]``.
        strengths: read strengths β ≥ 1, ``[B, R]``.
        eps: the epsilon of :func:`content_weights`.

    Returns:
        ``(new_memory, content)``: M_t ``[B, N, W]`` and C(M_t, k, β) ``[B, R, N]``.

    >>> m, c = write_and_read_content(torch.zeros(1, 2, 2), torch.tensor([[1.0, 0.0]]),
    ...     torch.ones(1, 2), torch.tensor([[1.0, 0.0]]), torch.tensor([[[1.0, 0.0]]]),
    ...     torch.ones(1, 1))
    >>> m[0, 0], c.round(decimals=4)  # slot 0 now holds v; the key matches it (cosine 1)
    (tensor([1., 0.]), tensor([[[0.7311, 0.2689]]]))
    """
    if memory.requires_grad:
        raise ValueError(
            "write_and_read_content needs a detached memory (got one that requires grad); "
            "use erase_and_add and content_weights to differentiate through it"
        )
    new, dot, sq_norms = _WriteAndContent.apply(memory, w, erase, write_vector, keys.contiguous())
    denom = _norms(keys, eps).unsqueeze(-1) * torch.sqrt(sq_norms + eps).unsqueeze(-2) + eps
    content = torch.softmax(dot / denom * strengths.unsqueeze(-1), dim=-1)
    return new, content


def read_vectors_written(
    new_memory: torch.Tensor,
    memory: torch.Tensor,
    w: torch.Tensor,
    erase: torch.Tensor,
    write_vector: torch.Tensor,
    read_weights: torch.Tensor,
) -> torch.Tensor:
    """Read vectors r = w^r M_t (:func:`read_vectors`) for M_t from :func:`write_and_read_content`.

    The gradient w.r.t. M_t is sent to w^w_t, e_t and v_t through M_t = M_{t−1} +
    w^w_t(v_tᵀ − M_{t−1}∘e_tᵀ), so ``new_memory`` itself is not differentiated (pass it
    as returned; ``memory`` must be the detached M_{t−1} it was written from).

    Args:
        new_memory: M_t, ``[B, N, W]``.
        memory: M_{t−1}, ``[B, N, W]`` (detached).
        w: write weighting w^w_t, ``[B, N]``.
        erase: e_t, ``[B, W]``.
        write_vector: v_t, ``[B, W]``.
        read_weights: w^r_t, ``[B, R, N]``.

    Returns:
        ``[B, R, W]``.

    >>> zero = torch.zeros(1, 2, 2)
    >>> read_vectors_written(torch.eye(2).unsqueeze(0), zero, torch.zeros(1, 2),
    ...     torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([[[0.25, 0.75]]]))
    tensor([[[0.2500, 0.7500]]])
    """
    return _ReadFromWritten.apply(
        new_memory.detach(), memory, w, erase, write_vector, read_weights.contiguous()
    )
