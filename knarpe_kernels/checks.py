"""Argument validation shared by every backend.

Everything here looks only at shapes, dtypes and devices (host metadata): no device
synchronisation, so it is safe on the hot path and under CUDA-graph capture.
"""

from __future__ import annotations

from typing import Optional, Tuple, Union

import torch
from torch import Tensor


def _shape(t) -> str:
    return str(tuple(t.shape)) if isinstance(t, Tensor) else type(t).__name__


def check_tensor(name: str, t, *, floating: Optional[bool] = None, dtype: Optional[torch.dtype] = None) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if floating and not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if dtype is not None and t.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype}, got {t.dtype}")
    return t


def check_k(k, name: str = "k") -> int:
    if isinstance(k, bool) or not isinstance(k, int):
        raise TypeError(f"{name} must be a positive int, got {type(k).__name__} {k!r}")
    if k <= 0:
        raise ValueError(f"{name} must be a positive int, got {k}")
    return k


def check_same_device(**tensors) -> None:
    items = [(n, t) for n, t in tensors.items() if isinstance(t, Tensor)]
    if not items:
        return
    first_name, first = items[0]
    for name, t in items[1:]:
        if t.device != first.device:
            raise ValueError(f"{name} is on {t.device} but {first_name} is on {first.device}; "
                             f"all tensors of one call must be on one device")


def check_pose(name: str, pose, batch: Optional[int] = None, count: Optional[int] = None,
               count_name: str = "") -> Tensor:
    check_tensor(name, pose, floating=True)
    if pose.dim() != 3 or pose.shape[-1] != 3:
        raise ValueError(f"{name} must be [B, {count_name or 'n'}, 3] (x, y, yaw), got {_shape(pose)}")
    if batch is not None and pose.shape[0] != batch:
        raise ValueError(f"{name} has batch {pose.shape[0]}, expected B = {batch}")
    if count is not None and pose.shape[1] != count:
        raise ValueError(f"{name} has {pose.shape[1]} tokens, expected {count_name} = {count}")
    return pose


def check_mask(name: str, mask, shape: Tuple[int, ...], dims: str) -> Optional[Tensor]:
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise TypeError(f"{name} must be a bool tensor of shape {dims} = {list(shape)}, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor (True = padding), got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {dims} = {list(shape)}, got {list(mask.shape)}")
    return mask


def check_dist_limit(dist_limit, B: int, M: int) -> Union[None, float, Tensor]:
    if dist_limit is None:
        return None
    if isinstance(dist_limit, bool):
        raise TypeError("dist_limit must be a float or a [B, M] float tensor, got bool")
    if isinstance(dist_limit, (int, float)):
        return float(dist_limit)
    if not isinstance(dist_limit, Tensor):
        raise TypeError(f"dist_limit must be a float or a [B, M] float tensor, got {type(dist_limit).__name__}")
    if not dist_limit.is_floating_point():
        raise TypeError(f"dist_limit must be a floating-point tensor, got {dist_limit.dtype}")
    if dist_limit.dim() == 0:
        return dist_limit.expand(B, M)
    if tuple(dist_limit.shape) != (B, M):
        raise ValueError(f"dist_limit must be a float or a [B, M] = [{B}, {M}] tensor, got {list(dist_limit.shape)}")
    return dist_limit


def check_knn_args(q_pose, kv_pose, k, kv_invalid, dist_limit, q_invalid=None):
    """Validate the arguments of knn_select; returns (k, dist_limit normalised)."""
    check_pose("q_pose", q_pose, count_name="M")
    B, M = q_pose.shape[:2]
    check_pose("kv_pose", kv_pose, batch=B, count_name="N")
    N = kv_pose.shape[1]
    k = check_k(k)
    check_mask("kv_invalid", kv_invalid, (B, N), "[B, N]")
    check_mask("q_invalid", q_invalid, (B, M), "[B, M]")
    dist_limit = check_dist_limit(dist_limit, B, M)
    check_same_device(q_pose=q_pose, kv_pose=kv_pose, kv_invalid=kv_invalid, q_invalid=q_invalid,
                      dist_limit=dist_limit if isinstance(dist_limit, Tensor) else None)
    return k, dist_limit


def check_knn(knn, B: int, M: int, N: int):
    """A reused selection ``knn=(idx, masked)``: idx [B, M, k] integer, masked [B, M, k] bool."""
    if not (isinstance(knn, (tuple, list)) and len(knn) == 2):
        raise TypeError("knn must be a tuple (idx, masked) as returned by knn_select")
    idx, masked = knn
    check_tensor("knn idx", idx)
    if idx.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"knn idx must be an int64 or int32 tensor, got {idx.dtype}")
    if idx.dim() != 3 or tuple(idx.shape[:2]) != (B, M):
        raise ValueError(f"knn idx must be [B, M, k] = [{B}, {M}, k], got {list(idx.shape)}")
    check_mask("knn masked", masked, tuple(idx.shape), "[B, M, k]")
    if idx.shape[2] == 0:
        raise ValueError("knn idx must have k >= 1 slots")
    # Indices are not range-checked on the device (that would need a sync); backends read only
    # clamped indices, so an out-of-range index can never read outside kv.
    return idx, masked


def check_attention_args(q, kv, q_pose, kv_pose, *, d_model: int, kv_invalid, q_invalid, dist_limit, k, knn,
                         autocast: bool = False):
    """Validate a KnarpeAttention call. Returns (G or None when q is [B, M, D], k, dist_limit).

    ``autocast``: torch.autocast is on for q's device; q and kv may then differ in dtype (both
    are computed in the autocast dtype, as F.linear would)."""
    check_tensor("q", q, floating=True)
    check_tensor("kv", kv, floating=True)
    if q.dim() not in (3, 4):
        raise ValueError(f"q must be [B, M, D] or [B, M, G, D], got {_shape(q)}")
    if q.shape[-1] != d_model:
        raise ValueError(f"q has feature size {q.shape[-1]}, expected D = d_model = {d_model}")
    if kv.dim() != 3:
        raise ValueError(f"kv must be [B, N, D], got {_shape(kv)}")
    if kv.shape[-1] != d_model:
        raise ValueError(f"kv has feature size {kv.shape[-1]}, expected D = d_model = {d_model}")
    B, M = q.shape[:2]
    N = kv.shape[1]
    if kv.shape[0] != B:
        raise ValueError(f"kv has batch {kv.shape[0]}, expected B = {B} (from q)")
    if q.dtype != kv.dtype and not autocast:
        raise TypeError(f"q and kv must have one dtype, got q {q.dtype} and kv {kv.dtype} (or run under "
                        "torch.autocast, which computes both in its dtype)")
    check_pose("q_pose", q_pose, batch=B, count=M, count_name="M")
    check_pose("kv_pose", kv_pose, batch=B, count=N, count_name="N")
    check_mask("kv_invalid", kv_invalid, (B, N), "[B, N]")
    check_mask("q_invalid", q_invalid, (B, M), "[B, M]")
    dist_limit = check_dist_limit(dist_limit, B, M)
    if knn is not None:
        idx, _ = check_knn(knn, B, M, N)
        if k is not None and check_k(k) != idx.shape[2]:
            raise ValueError(f"k = {k} does not match the reused selection's {idx.shape[2]} slots")
        k = idx.shape[2]
    elif k is None:
        raise ValueError("k must be given when no knn=(idx, masked) selection is reused")
    else:
        k = check_k(k)
    check_same_device(q=q, kv=kv, q_pose=q_pose, kv_pose=kv_pose, kv_invalid=kv_invalid, q_invalid=q_invalid,
                      dist_limit=dist_limit if isinstance(dist_limit, Tensor) else None,
                      knn_idx=knn[0] if knn is not None else None, knn_masked=knn[1] if knn is not None else None)
    G = q.shape[2] if q.dim() == 4 else None
    return G, k, dist_limit
