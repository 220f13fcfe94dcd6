"""Functional API: validate once, pick a backend, run it.

``knn_select`` and ``knarpe_attention`` are what the module and users call; each backend
below receives already-validated arguments.
"""

from __future__ import annotations

from typing import Optional, Tuple, Union

import torch
from torch import Tensor

from . import ops, reference
from .checks import check_attention_args, check_knn_args
from .dispatch import Call, autocast_on, choose_backend, compute_dtype, interpreter_on, triton_available
from .encoding import check_d_rpe, gather_tokens, geometry_dtype

Knn = Tuple[Tensor, Tensor]


def _triton_knn_runs_on(device: torch.device) -> bool:
    if triton_available() is not None:
        return False
    return device.type == "cuda"


def knn_select(q_pose: Tensor, kv_pose: Tensor, k: int, *, kv_invalid: Optional[Tensor] = None,
               dist_limit: Union[None, float, Tensor] = None, q_invalid: Optional[Tensor] = None,
               backend: str = "auto") -> Knn:
    """The k nearest valid keys of every query: ``(idx, masked)``, both ``[B, M, k]``.

    ``idx`` (int64) indexes the key set, sorted by ascending distance; ``masked`` (bool) marks
    slots that are empty (fewer than k valid keys, in particular when k > N: then only N slots
    can be real) or whose key lies farther than ``dist_limit`` (a float or a [B, M] tensor),
    and every slot of a query flagged in ``q_invalid`` (bool [B, M]: padding queries).
    Masked slots hold an in-range index with no meaning (0 when empty). Keys whose distance is
    NaN/inf (non-finite poses) are never selected; a query with a non-finite pose gets only
    masked slots. On CUDA the Triton kernel runs (ties go to the lower index); elsewhere the
    reference (dense distances + torch.topk). ``backend='triton'`` on CPU tensors runs the
    kernel through the interpreter when ``TRITON_INTERPRET=1``.
    """
    k, dist_limit = check_knn_args(q_pose, kv_pose, k, kv_invalid, dist_limit, q_invalid)
    if backend not in ("auto", "triton", "reference"):
        raise ValueError(f"backend must be 'auto', 'triton' or 'reference', got {backend!r}")
    use_triton = backend == "triton" or (backend == "auto" and _triton_knn_runs_on(q_pose.device))
    if use_triton:
        if q_pose.device.type == "cpu" and not interpreter_on():
            raise RuntimeError("backend='triton' on CPU tensors needs TRITON_INTERPRET=1")
        return ops.knn_select_op(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit,
                                 q_invalid=q_invalid)
    return reference.knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit,
                                q_invalid=q_invalid)


def restrict_selection(knn: Knn, q_pose: Tensor, kv_pose: Tensor, kv_invalid: Optional[Tensor],
                       dist_limit: Union[None, float, Tensor]) -> Knn:
    """Apply kv_invalid and dist_limit to a reused selection (they mask slots, never add any)."""
    idx, masked = knn
    N = kv_pose.shape[1]
    if N == 0:
        return idx, torch.ones_like(masked)
    safe = idx.long().clamp(0, N - 1)
    if kv_invalid is not None:
        masked = masked | torch.gather(kv_invalid, 1, safe.flatten(1)).view_as(masked)
    if dist_limit is not None:
        dtype = geometry_dtype(q_pose)
        key_xy = gather_tokens(kv_pose[..., :2].detach().to(dtype), safe)
        d = key_xy - q_pose[:, :, None, :2].detach().to(dtype)
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
        masked = masked | reference.limit_mask(d2, dist_limit)
    return idx, masked


def check_weights(d_model: int, n_head: int, in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias,
                  rpe_weight, rpe_bias) -> int:
    """Shapes of the published AttentionRPE parameters; returns d_rpe."""
    D = d_model
    if n_head <= 0 or D % n_head:
        raise ValueError(f"d_model = {D} must be divisible by n_head = {n_head}")
    expect = {"in_proj_weight": (3 * D, D), "out_proj_weight": (D, D)}
    given = {"in_proj_weight": in_proj_weight, "out_proj_weight": out_proj_weight}
    if in_proj_bias is not None:
        expect["in_proj_bias"], given["in_proj_bias"] = (3 * D,), in_proj_bias
    if out_proj_bias is not None:
        expect["out_proj_bias"], given["out_proj_bias"] = (D,), out_proj_bias
    for name, shape in expect.items():
        if tuple(given[name].shape) != shape:
            raise ValueError(f"{name} must have shape {list(shape)}, got {list(given[name].shape)}")
    if rpe_weight.dim() != 2 or rpe_weight.shape[0] != 2 * D:
        raise ValueError(f"mlp_rpe.weight must be [2 * d_model, d_rpe] = [{2 * D}, d_rpe], got {list(rpe_weight.shape)}")
    d_rpe = rpe_weight.shape[1]
    check_d_rpe(d_rpe)
    if rpe_bias is not None and tuple(rpe_bias.shape) != (2 * D,):
        raise ValueError(f"mlp_rpe.bias must have shape [{2 * D}], got {list(rpe_bias.shape)}")
    return d_rpe


def knarpe_attention(
    q: Tensor, kv: Tensor, q_pose: Tensor, kv_pose: Tensor, k: Optional[int] = None, *,
    in_proj_weight: Tensor, in_proj_bias: Optional[Tensor], out_proj_weight: Tensor,
    out_proj_bias: Optional[Tensor], rpe_weight: Tensor, rpe_bias: Optional[Tensor], n_head: int,
    kv_invalid: Optional[Tensor] = None, q_invalid: Optional[Tensor] = None,
    dist_limit: Union[None, float, Tensor] = None, knn: Optional[Knn] = None, return_knn: bool = False,
    dropout_p: float = 0.0, training: bool = False, backend: str = "auto", deterministic: Optional[bool] = None,
):
    """KNARPE attention (see docs/design.md). Returns ``out`` or ``(out, (idx, masked))``.

    ``deterministic`` (triton backend): True makes the backward bitwise reproducible (a
    key-centric reduction instead of atomics); None follows torch.are_deterministic_algorithms_enabled().
    """
    d_model = in_proj_weight.shape[1]
    G, k, dist_limit = check_attention_args(q, kv, q_pose, kv_pose, d_model=d_model, kv_invalid=kv_invalid,
                                            q_invalid=q_invalid, dist_limit=dist_limit, k=k, knn=knn,
                                            autocast=isinstance(q, Tensor) and autocast_on(q.device.type))
    d_rpe = check_weights(d_model, n_head, in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias,
                          rpe_weight, rpe_bias)
    if in_proj_weight.device != q.device:
        raise ValueError(f"q is on {q.device} but the parameters are on {in_proj_weight.device}")
    dtype = compute_dtype(q)
    if not autocast_on(q.device.type) and q.dtype != in_proj_weight.dtype:
        raise TypeError(f"q/kv dtype {q.dtype} does not match the parameters' {in_proj_weight.dtype}: "
                        f"cast the module (module.to({q.dtype})) or run under torch.autocast")
    if not 0.0 <= dropout_p < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout_p}")
    weights = (in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias, rpe_weight, rpe_bias)
    needs_grad = torch.is_grad_enabled() and (
        q.requires_grad or kv.requires_grad or any(w is not None and w.requires_grad for w in weights))
    call = Call(device=q.device, dtype=dtype, d_head=d_model // n_head, d_rpe=d_rpe, k=k, groups=G or 1,
                needs_grad=needs_grad)
    choice = choose_backend(call, backend)
    p = dropout_p if training else 0.0
    if knn is not None and (kv_invalid is not None or dist_limit is not None):
        knn = restrict_selection(knn, q_pose, kv_pose, kv_invalid, dist_limit)
    if choice.chosen == "triton":
        from .triton.attention_fwd import knarpe_attention_triton

        # the backend zeroes the padding itself (reference.zero_padding), so its copies are
        # referenced only there and die after the input projections; an inference call under
        # autocast casts first and zeroes its own cast in place: no full-precision copy lives
        # through the call
        cast_to = dtype if not needs_grad and dtype != q.dtype else None
        out, knn = knarpe_attention_triton(
            q, kv, q_pose, kv_pose, k, *weights, n_head=n_head, kv_invalid=kv_invalid, q_invalid=q_invalid,
            dist_limit=dist_limit, knn=knn, dropout_p=p, deterministic=deterministic, cast_to=cast_to)
    else:
        q, kv = reference.zero_padding(q, kv, q_invalid, kv_invalid)
        if knn is None:
            knn = knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit,
                             backend="reference" if choice.chosen == "reference" else "auto")
        out = reference.knarpe_attention(q, kv, q_pose, kv_pose, knn[0], knn[1], *weights, n_head=n_head,
                                         q_invalid=q_invalid, dropout_p=p, training=p > 0)
    return (out, knn) if return_knn else out
