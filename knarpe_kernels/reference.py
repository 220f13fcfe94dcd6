"""The gather implementation of KNARPE: the oracle every fast backend is tested against.

Plain, vectorised PyTorch (no loops over tokens), any float dtype including float64, autograd
through everything but the poses. Unlike the published code it projects k and v once per key
token and gathers the projections, instead of gathering token features and projecting them k
times; the per-pair tensors [B, M, k, 2D] (gathered k, v and the projected encoding) are still
materialised, which is exactly the memory the fused kernels avoid.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from .dispatch import autocast_on
from .encoding import gather_tokens, geometry_dtype, pose_encoding, relative_pose


def limit_mask(d2: Tensor, dist_limit: Union[None, float, Tensor]) -> Optional[Tensor]:
    """True where a squared distance lies beyond the limit: ``d2 > lim * |lim|``.

    A negative limit masks everything, +inf and NaN mask nothing.
    """
    if dist_limit is None:
        return None
    if isinstance(dist_limit, Tensor):
        lim = dist_limit.to(d2.dtype)[..., None]
        return d2 > lim * lim.abs()
    return d2 > dist_limit * abs(dist_limit)


def knn_select(q_pose: Tensor, kv_pose: Tensor, k: int, kv_invalid: Optional[Tensor] = None,
               dist_limit: Union[None, float, Tensor] = None, q_invalid: Optional[Tensor] = None
               ) -> Tuple[Tensor, Tensor]:
    """Dense distances + ``torch.topk``: (idx int64 [B, M, k], masked bool [B, M, k]).

    Sorted by ascending distance. Ties at equal distance are broken by torch.topk (the Triton
    kernel guarantees the lower index). Slots beyond the number of valid keys are masked and
    hold index 0; keys with a non-finite distance (NaN/inf poses) are never selected. Queries
    flagged in ``q_invalid`` have every slot masked (their indices stay the selection's).
    Expects arguments already validated (see ``checks.check_knn_args``).
    """
    B, M = q_pose.shape[:2]
    N = kv_pose.shape[1]
    idx = torch.zeros(B, M, k, dtype=torch.int64, device=q_pose.device)
    masked = torch.ones(B, M, k, dtype=torch.bool, device=q_pose.device)
    if N == 0 or M == 0 or B == 0:
        return idx, masked
    dtype = geometry_dtype(q_pose)
    qp, kp = q_pose.detach().to(dtype), kv_pose.detach().to(dtype)
    dx = kp[:, None, :, 0] - qp[:, :, None, 0]
    dy = kp[:, None, :, 1] - qp[:, :, None, 1]
    d2 = dx * dx + dy * dy  # [B, M, N]
    d2 = torch.where(torch.isfinite(d2), d2, torch.full_like(d2, math.inf))
    if kv_invalid is not None:
        d2 = d2.masked_fill(kv_invalid[:, None, :], math.inf)
    kk = min(k, N)
    d2_k, idx_k = torch.topk(d2, kk, dim=-1, largest=False, sorted=True)
    masked_k = torch.isinf(d2_k)
    beyond = limit_mask(d2_k, dist_limit)
    if beyond is not None:
        masked_k = masked_k | beyond
    idx[..., :kk] = torch.where(masked_k, torch.zeros_like(idx_k), idx_k)
    masked[..., :kk] = masked_k
    if q_invalid is not None:
        masked |= q_invalid[:, :, None]
    return idx, masked


def knarpe_attention(
    q: Tensor,
    kv: Tensor,
    q_pose: Tensor,
    kv_pose: Tensor,
    idx: Tensor,
    masked: Tensor,
    in_proj_weight: Tensor,
    in_proj_bias: Optional[Tensor],
    out_proj_weight: Tensor,
    out_proj_bias: Optional[Tensor],
    rpe_weight: Tensor,
    rpe_bias: Optional[Tensor],
    n_head: int,
    q_invalid: Optional[Tensor] = None,
    dropout_p: float = 0.0,
    training: bool = False,
) -> Tensor:
    """KNARPE attention over a given neighbour selection (contract section 4).

    q [B, M, D] or [B, M, G, D]; kv [B, N, D]; idx/masked [B, M, k]. Returns q's shape.
    """
    squeeze = q.dim() == 3
    if squeeze:
        q = q[:, :, None]
    B, M, G, D = q.shape
    N = kv.shape[1]
    H = n_head
    dh = D // H
    d_rpe = rpe_weight.shape[1]
    masked = masked.clone() if q_invalid is None else masked | q_invalid[:, :, None]
    if N == 0:
        masked = torch.ones_like(masked)
    empty = masked.all(-1)  # [B, M]: no neighbour left -> output exactly 0

    w_q, w_kv = in_proj_weight.split([D, 2 * D])
    b_q, b_kv = in_proj_bias.split([D, 2 * D]) if in_proj_bias is not None else (None, None)
    q_proj = F.linear(q, w_q, b_q)  # [B, M, G, D]
    if N == 0:  # nothing to attend to; keep the graph so every parameter gets a (zero) gradient
        out = F.linear(q_proj, out_proj_weight, out_proj_bias)
        out = out + 0.0 * (rpe_weight.sum() + (rpe_bias.sum() if rpe_bias is not None else 0.0))
        out = out.masked_fill(torch.ones_like(out, dtype=torch.bool), 0.0)
        return out[:, :, 0] if squeeze else out
    kv_proj = F.linear(kv, w_kv, b_kv)  # [B, N, 2D], once per key token
    idx = idx.long().clamp(0, N - 1)
    kv_nbr = gather_tokens(kv_proj, idx)  # [B, M, k, 2D]
    kv_nbr = kv_nbr.masked_fill(masked[..., None], 0.0)  # masked slots may point at NaN padding

    with torch.no_grad():
        rel = relative_pose(q_pose.detach(), kv_pose.detach(), idx)
        # a neighbour with a non-finite relative pose (e.g. a NaN yaw) is masked out
        masked = masked | ~torch.isfinite(rel).all(-1)
        rel = rel.masked_fill(masked[..., None], 0.0)
        empty = masked.all(-1)
        rpe = pose_encoding(rel, d_rpe)
    if not autocast_on(q.device.type):  # under autocast F.linear casts it
        rpe = rpe.to(rpe_weight.dtype)
    rpe_kv = F.linear(rpe, rpe_weight, rpe_bias)  # [B, M, k, 2D]

    K = idx.shape[-1]
    key = (kv_nbr[..., :D] + rpe_kv[..., :D]).reshape(B, M, K, H, dh)
    value = (kv_nbr[..., D:] + rpe_kv[..., D:]).reshape(B, M, K, H, dh)
    qh = q_proj.reshape(B, M, G, H, dh)
    logits = torch.einsum("bmghd,bmkhd->bmghk", qh, key) / math.sqrt(dh)
    logits = logits.masked_fill(masked[:, :, None, None, :], -math.inf)
    logits = logits.masked_fill(empty[:, :, None, None, None], 0.0)  # avoid NaN rows
    softmax_dtype = torch.float64 if logits.dtype == torch.float64 else torch.float32
    attn = torch.softmax(logits.to(softmax_dtype), dim=-1).to(value.dtype)
    if dropout_p > 0.0 and training:
        attn = F.dropout(attn, dropout_p, training=True)
    z = torch.einsum("bmghk,bmkhd->bmghd", attn, value).reshape(B, M, G, D)
    out = F.linear(z, out_proj_weight, out_proj_bias)
    out = out.masked_fill(empty[:, :, None, None], 0.0)
    return out[:, :, 0] if squeeze else out


def zero_padding(q: Tensor, kv: Tensor, q_invalid: Optional[Tensor], kv_invalid: Optional[Tensor],
                 cast_to: Optional[torch.dtype] = None) -> Tuple[Tensor, Tensor]:
    """(q, kv) with the rows of padded tokens zeroed (new tensors where a mask is given), cast to
    ``cast_to`` first if it is not None: padding may hold NaN features, and no 0 * NaN may reach
    outputs or gradients (every backend's inputs). Self-attention with one mask (``q is kv`` and
    ``q_invalid is kv_invalid``) makes one tensor and returns it twice, so the backend still sees
    ``q is kv`` (one projection GEMM for both) and the call keeps one copy instead of two."""

    def zeroed(x: Tensor, invalid: Optional[Tensor]) -> Tensor:
        fresh = cast_to is not None and x.dtype != cast_to
        if fresh:
            x = x.to(cast_to)
        if invalid is None:
            return x
        rows = invalid.view(*invalid.shape, *([1] * (x.dim() - 2)))
        return x.masked_fill_(rows, 0.0) if fresh else x.masked_fill(rows, 0.0)  # (never the caller's tensor)

    if q is kv and q_invalid is kv_invalid:
        q = kv = zeroed(kv, kv_invalid)
        return q, kv
    return zeroed(q, q_invalid), zeroed(kv, kv_invalid)


# ------------------------------------------------------------------------------------------
# the attention core (what ``knarpe::attention_core`` computes), gather-based
# ------------------------------------------------------------------------------------------
def to_internal_rpe_order(x: Tensor) -> Tensor:
    """Reorder the last (d_rpe) axis from the published channel order to the kernels' internal
    one (cos and sin of each angle side by side; see ``triton.attention_fwd.internal_rpe_order``).

    Views, two concatenations and a stack: no index tensor, so it traces, exports and captures
    as is; three launches forward and one (the split's cat) backward, where slices and
    transposing copies cost ~9 on the weights of every training call.
    """
    d_rpe = x.shape[-1]
    n8, n4 = d_rpe // 8, d_rpe // 4
    # published: [cos x (n8), sin x (n8), cos y (n8), sin y (n8), cos yaw (n4), sin yaw (n4)]
    cos_x, sin_x, cos_y, sin_y, cos_yaw, sin_yaw = x.split([n8, n8, n8, n8, n4, n4], dim=-1)
    cos, sin = torch.cat([cos_x, cos_y, cos_yaw], dim=-1), torch.cat([sin_x, sin_y, sin_yaw], dim=-1)
    return torch.stack([cos, sin], dim=-1).flatten(-2)  # internal: (cos_i, sin_i) side by side


def core_dropout_keep(shape, dropout_p: float, seed: Tensor, device) -> Optional[Tensor]:
    """The reference core's dropout mask (bool, True = kept) of shape [B, M, G, H, K], drawn from a
    torch generator seeded with ``seed``: forward and backward draw the same mask. (The Triton
    kernels draw theirs with Philox inside the kernel: the masks differ, the distribution not.)"""
    if dropout_p <= 0.0:
        return None
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed.reshape(-1)[0]))
    return torch.rand(shape, generator=gen, device=device) >= dropout_p


def _core_pairs(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked):
    """What forward and backward share: validity, gathered k / v, rho, the logits (acc dtype)."""
    B, M, G, D = q_scaled.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    N, K = kv_proj.shape[1], idx.shape[2]
    dh = D // H
    acc = torch.float64 if q_scaled.dtype == torch.float64 else torch.float32
    idx = idx.long()
    valid = ~masked & (idx >= 0) & (idx < N)
    nbr = torch.where(valid, idx, torch.zeros_like(idx))
    if N == 0:
        valid = torch.zeros_like(valid)
        kv_proj = kv_proj.new_zeros(B, 1, 2 * D)
        kv_pose = kv_pose.new_zeros(B, 1, 3)
    rel = relative_pose(q_pose.detach(), kv_pose.detach(), nbr)
    valid = valid & torch.isfinite(rel).all(-1)
    rel = torch.where(valid[..., None], rel, torch.zeros_like(rel))
    rho = to_internal_rpe_order(pose_encoding(rel, d_rpe))  # geometry dtype
    rho = rho.to(qhat.dtype).to(acc)  # the kernels' dot operand is in the compute dtype
    kvn = gather_tokens(kv_proj.to(acc), nbr)
    kvn = torch.where(valid[..., None], kvn, torch.zeros_like(kvn))
    key, value = kvn[..., :D].reshape(B, M, K, H, dh), kvn[..., D:].reshape(B, M, K, H, dh)
    qh = q_scaled.to(acc).reshape(B, M, G, H, dh)
    s = torch.einsum("bmghd,bmkhd->bmghk", qh, key) + torch.einsum("bmghc,bmkc->bmghk", qhat.to(acc), rho)
    pair_ok = valid[:, :, None, None, :]
    return valid, nbr, rho, key, value, qh, s, pair_ok


def attention_core(q_scaled: Tensor, qhat: Tensor, kv_proj: Tensor, q_pose: Tensor, kv_pose: Tensor,
                   idx: Tensor, masked: Tensor, dropout_p: float = 0.0, seed: Optional[Tensor] = None,
                   keep: Optional[Tensor] = None):
    """The fused kernels' core in plain torch: ``(z, sigma, lse, kept)`` from the same inputs.

    q_scaled [B, M, G, D], qhat [B, M, G, H, d_rpe] (internal channel order), kv_proj [B, N, 2D]
    (one compute dtype), poses, the selection idx/masked [B, M, K]. Outputs in fp32 (fp64 for
    fp64 inputs): z [B, M, G, D], sigma [B, M, G, H, d_rpe] (internal order), lse and kept
    [B, M, G, H] (lse = -inf and everything else 0 for a row with no valid neighbour). Slots
    with an out-of-range index or a non-finite relative pose count as masked, as in the kernels.
    Differentiable w.r.t. q_scaled, qhat and kv_proj. Dropout: ``keep`` (bool [B, M, G, H, K])
    if given, else ``core_dropout_keep`` from ``seed``.
    """
    B, M, G, D = q_scaled.shape
    valid, nbr, rho, key, value, qh, s, pair_ok = _core_pairs(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked)
    s = torch.where(pair_ok, s, torch.full_like(s, -math.inf))
    m = s.amax(-1, keepdim=True).detach()
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    e = torch.where(pair_ok, torch.exp(s - m), torch.zeros_like(s))
    l_sum = e.sum(-1)
    has = l_sum > 0
    l_safe = torch.where(has, l_sum, torch.ones_like(l_sum))
    lse = torch.where(has, m[..., 0] + torch.log(l_safe), torch.full_like(l_sum, -math.inf))
    alpha = e / l_safe[..., None]
    if keep is None and dropout_p > 0.0 and seed is not None:
        keep = core_dropout_keep(alpha.shape, dropout_p, seed, alpha.device)
    if keep is not None and dropout_p > 0.0:
        alpha = torch.where(keep, alpha / (1.0 - dropout_p), torch.zeros_like(alpha))
    z = torch.einsum("bmghk,bmkhd->bmghd", alpha, value).reshape(B, M, G, D)
    sigma = torch.einsum("bmghk,bmkc->bmghc", alpha, rho)
    kept = alpha.sum(-1)
    return z, sigma, lse, kept


def attention_core_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept,
                            dz, dsigma, dlse, dkept, dropout_p: float = 0.0, seed: Optional[Tensor] = None,
                            keep: Optional[Tensor] = None):
    """Gradients (dq_scaled, dqhat, dkv_proj) of :func:`attention_core`, written out (no autograd:
    this runs inside the ``knarpe::attention_core_backward`` op, below the autograd dispatch).

    Same formulas as the fused backward (triton/attention_bwd.py): with a' = alpha c,
    da' = dz . v + dsigma . rho + dkept, Delta = dz . z + dsigma . sigma + dkept kept - dlse,
    ds = alpha (c da' - Delta); dq = sum ds k, dqhat = sum ds rho, dk, dv scattered per key.
    ``sigma`` None: ``z`` holds z + W^v_h sigma and ``dsigma`` is W^v_h^T dz (the value product's
    chain rule), so Delta = dz . z + dkept kept - dlse needs no sigma.
    Dropout: ``keep`` (the forward's mask) if given, else ``core_dropout_keep`` from ``seed``.
    """
    B, M = q_scaled.shape[:2]
    N, D = kv_proj.shape[1], q_scaled.shape[3]
    dq, dqhat, ds, a_drop, qh, dz_h, nbr, valid = core_backward_pairs(
        q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, dz, dsigma, dlse, dkept,
        dropout_p=dropout_p, seed=seed, keep=keep)
    acc = ds.dtype
    dk = torch.einsum("bmghk,bmghd->bmkhd", ds, qh).reshape(B, M, -1, D)
    dv = torch.einsum("bmghk,bmghd->bmkhd", a_drop, dz_h).reshape(B, M, -1, D)
    dkv = torch.zeros(B * max(N, 1), 2 * D, dtype=acc, device=q_scaled.device)
    flat = (nbr + torch.arange(B, device=nbr.device).view(B, 1, 1) * max(N, 1)).reshape(-1)
    contrib = torch.cat([dk, dv], -1).reshape(-1, 2 * D) * valid.reshape(-1, 1).to(acc)
    dkv.index_add_(0, flat, contrib)
    dkv = dkv.view(B, max(N, 1), 2 * D)[:, :N]
    return dq, dqhat, dkv.to(kv_proj.dtype).contiguous()


def core_backward_pairs(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept,
                        dz, dsigma, dlse, dkept, dropout_p: float = 0.0, seed: Optional[Tensor] = None,
                        keep: Optional[Tensor] = None):
    """The query side of :func:`attention_core_backward` and the per-pair coefficients of its key
    side: (dq_scaled, dqhat, ds, a', qh, dz_h, nbr, valid) with ds and a' [B, M, G, H, K] in the
    accumulation dtype (dk_j = sum ds qh, dv_j = sum a' dz_h over the pairs that chose j).
    The Triton backward's torch fallback scatters them with its deterministic key kernel."""
    B, M, G, D = q_scaled.shape
    H = qhat.shape[3]
    dh = D // H
    valid, nbr, rho, key, value, qh, s, pair_ok = _core_pairs(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked)
    acc = s.dtype
    live = torch.isfinite(lse)
    lse_safe = torch.where(live, lse.to(acc), torch.zeros_like(lse, dtype=acc))
    ok = pair_ok & live[..., None]
    alpha = torch.where(ok, torch.exp(torch.where(ok, s - lse_safe[..., None], torch.zeros_like(s))),
                        torch.zeros_like(s))

    def _g(g, like):
        return torch.zeros_like(like, dtype=acc) if g is None else g.to(acc)

    dz, dsigma, dlse, dkept = _g(dz, z), _g(dsigma, qhat), _g(dlse, lse), _g(dkept, kept)
    dz, dsigma = torch.where(live[..., None].repeat_interleave(dh, -1).reshape(B, M, G, D), dz, 0.0), \
        torch.where(live[..., None], dsigma, 0.0)
    dz_h = dz.reshape(B, M, G, H, dh)
    qh = torch.where(live[..., None], qh, torch.zeros_like(qh))  # dead rows may hold NaN
    da = (torch.einsum("bmghd,bmkhd->bmghk", dz_h, value) + torch.einsum("bmghc,bmkc->bmghk", dsigma, rho)
          + dkept[..., None])
    if keep is None and seed is not None:
        keep = core_dropout_keep(alpha.shape, dropout_p, seed, alpha.device)
    if keep is not None and dropout_p > 0.0:
        a_drop = torch.where(keep, alpha / (1.0 - dropout_p), torch.zeros_like(alpha))
        da = torch.where(keep, da / (1.0 - dropout_p), torch.zeros_like(da))
    else:
        a_drop = alpha
    zz = torch.where(live[..., None].repeat_interleave(dh, -1).reshape(B, M, G, D), z.to(acc), 0.0)
    delta = (dz * zz).reshape(B, M, G, H, dh).sum(-1) + dkept * torch.where(live, kept.to(acc), 0.0) - dlse
    if sigma is not None:  # None: z is z + W^v_h sigma already (dsigma = W^v_h^T dz, see the docstring)
        delta = delta + (dsigma * torch.where(live[..., None], sigma.to(acc), 0.0)).sum(-1)
    ds = alpha * (da - delta[..., None])  # [B, M, G, H, K]
    dq = torch.einsum("bmghk,bmkhd->bmghd", ds, key).reshape(B, M, G, D)
    dqhat = torch.einsum("bmghk,bmkc->bmghc", ds, rho)
    return dq.to(q_scaled.dtype), dqhat.to(qhat.dtype), ds, a_drop, qh, dz_h, nbr, valid
