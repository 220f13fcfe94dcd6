"""Relative pose and its sinusoidal encoding: the geometry every backend mirrors.

For a query token i and a key token j with global poses (x, y, yaw):

    dx, dy = p_j - p_i
    x_ij   =  cos(yaw_i) dx + sin(yaw_i) dy        (p_j in i's frame)
    y_ij   = -sin(yaw_i) dx + cos(yaw_i) dy
    yaw_ij =  yaw_j - yaw_i                        (not wrapped: the encoding is periodic)

    RPE(r) = [PE(x), PE(y), AE(yaw)]               (d_rpe channels)
    PE(x)  = [cos(f_t x) for t] + [sin(f_t x) for t],  f_t = 1 / 1000^(2t / (d_rpe/4))
    AE(a)  = [cos((t+1) a) for t] + [sin((t+1) a) for t]

The frequencies are computed in float32, as the published checkpoints store them, and then
cast to the working dtype.
"""

from __future__ import annotations

import torch
from torch import Tensor

XY_THETA = 1000.0


def xy_frequencies(d_rpe: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """The d_rpe/8 frequencies of PE(x) and PE(y), computed in float32."""
    n = d_rpe // 4
    exponent = torch.arange(0, n, 2, device=device)[: n // 2].float() / n
    return (1.0 / (XY_THETA**exponent)).to(dtype)


def yaw_frequencies(d_rpe: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """The d_rpe/4 integer frequencies 1, 2, ... of AE(yaw)."""
    n = d_rpe // 2
    return (torch.arange(n // 2, device=device) + 1.0).to(dtype)


def check_d_rpe(d_rpe: int) -> None:
    if isinstance(d_rpe, bool) or not isinstance(d_rpe, int) or d_rpe <= 0 or d_rpe % 8:
        raise ValueError(f"d_rpe must be a positive multiple of 8 (PE(x), PE(y) and AE(yaw) each split "
                         f"into cos and sin halves), got {d_rpe!r}")


def _sinusoid(angle: Tensor) -> Tensor:
    return torch.cat([angle.cos(), angle.sin()], dim=-1)


def pose_encoding(rel_pose: Tensor, d_rpe: int) -> Tensor:
    """RPE of relative poses ``rel_pose[..., 3]`` (x, y, yaw) -> ``[..., d_rpe]``.

    Computed in float32 (float64 if rel_pose is float64) and returned in that dtype.
    """
    check_d_rpe(d_rpe)
    if not isinstance(rel_pose, Tensor) or rel_pose.shape[-1:] != (3,):
        raise ValueError(f"rel_pose must be a tensor of shape [..., 3], got "
                         f"{tuple(rel_pose.shape) if isinstance(rel_pose, Tensor) else type(rel_pose)}")
    if not rel_pose.is_floating_point():
        raise TypeError(f"rel_pose must be a floating tensor, got {rel_pose.dtype}")
    dtype = torch.float64 if rel_pose.dtype == torch.float64 else torch.float32
    rel = rel_pose.to(dtype)
    f_xy = xy_frequencies(d_rpe, dtype, rel.device)
    f_yaw = yaw_frequencies(d_rpe, dtype, rel.device)
    return torch.cat(
        [
            _sinusoid(rel[..., 0:1] * f_xy),
            _sinusoid(rel[..., 1:2] * f_xy),
            _sinusoid(rel[..., 2:3] * f_yaw),
        ],
        dim=-1,
    )


def geometry_dtype(pose: Tensor) -> torch.dtype:
    """Poses are handled in float32, or float64 when given in float64."""
    return torch.float64 if pose.dtype == torch.float64 else torch.float32


def gather_tokens(x: Tensor, idx: Tensor) -> Tensor:
    """``x[b, idx[b, m, j]]`` for x [B, N, C] and idx [B, M, k] -> [B, M, k, C]."""
    B, M, K = idx.shape
    flat = idx.reshape(B, M * K, 1).expand(B, M * K, x.shape[-1])
    return torch.gather(x, 1, flat).reshape(B, M, K, x.shape[-1])


def relative_pose(q_pose: Tensor, kv_pose: Tensor, idx: Tensor) -> Tensor:
    """Pose of key ``idx[b, m, j]`` in the frame of query m -> ``[B, M, k, 3]`` (x, y, yaw).

    ``idx`` must hold indices in ``[0, N)``; the masked slots that :func:`knn_select` returns
    satisfy that, and their relative poses are meaningless.
    """
    if idx.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"idx must be an int64 or int32 tensor, got {idx.dtype}")
    if q_pose.dim() != 3 or q_pose.shape[-1] != 3:
        raise ValueError(f"q_pose must be [B, M, 3], got {tuple(q_pose.shape)}")
    if kv_pose.dim() != 3 or kv_pose.shape[-1] != 3:
        raise ValueError(f"kv_pose must be [B, N, 3], got {tuple(kv_pose.shape)}")
    if idx.dim() != 3 or idx.shape[:2] != q_pose.shape[:2]:
        raise ValueError(f"idx must be [B, M, k] = [{q_pose.shape[0]}, {q_pose.shape[1]}, k], got {tuple(idx.shape)}")
    if kv_pose.shape[0] != q_pose.shape[0]:
        raise ValueError(f"kv_pose batch {kv_pose.shape[0]} does not match q_pose batch {q_pose.shape[0]}")
    dtype = geometry_dtype(q_pose)
    qp = q_pose.to(dtype)
    if kv_pose.shape[1] == 0:
        return qp.new_zeros(*idx.shape, 3)
    kp = gather_tokens(kv_pose.to(dtype), idx.long())  # [B, M, k, 3]
    dx = kp[..., 0] - qp[..., None, 0]
    dy = kp[..., 1] - qp[..., None, 1]
    cos, sin = qp[..., None, 2].cos(), qp[..., None, 2].sin()
    return torch.stack([cos * dx + sin * dy, cos * dy - sin * dx, kp[..., 2] - qp[..., None, 2]], dim=-1)
