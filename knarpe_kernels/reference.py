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
               dist_limit: Union[None, float, Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Dense distances + ``torch.topk``: (idx int64 [B, M, k], masked bool [B, M, k]).

    Sorted by ascending distance. Ties at equal distance are broken by torch.topk (the Triton
    kernel guarantees the lower index). Slots beyond the number of valid keys are masked and
    hold index 0; keys with a non-finite distance (NaN/inf poses) are never selected.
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
