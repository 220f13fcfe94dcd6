"""Residual add and layer norm in one launch, for the layer stacks around the KNARPE op.

A pre-LN transformer layer (HPTR's) adds each attention output to the residual stream and
normalises the sum for the next step: ``t = x + a``, ``n = layer_norm(t)``. As two aten launches
each reads and writes [rows, D] of tiny tensors (a streaming step: 64 rows of 256); here one
kernel writes both. The norm reads the sum as stored (rounded to its dtype), in fp32, as
``F.layer_norm`` does on a 16-bit tensor, so the results are those of the two launches up to
the last bit of the variance's summation order.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import triton
import triton.language as tl

MAX_D = 8192  # one program holds a whole row
POISON_OUTPUTS = False  # tests: outputs start as NaN, so an element the kernel misses shows


@triton.jit
def _add_layer_norm_kernel(x_ptr, a_ptr, w_ptr, b_ptr, t_ptr, n_ptr, R, D, eps,
                           HAS_W: tl.constexpr, HAS_B: tl.constexpr, BLOCK_R: tl.constexpr,
                           BLOCK_D: tl.constexpr):
    rows = tl.program_id(0).to(tl.int64) * BLOCK_R + tl.arange(0, BLOCK_R)
    cols = tl.arange(0, BLOCK_D)
    r_ok = rows < R
    c_ok = cols < D
    ok = r_ok[:, None] & c_ok[None, :]
    off = rows[:, None] * D + cols[None, :]
    x = tl.load(x_ptr + off, mask=ok, other=0.0).to(tl.float32)
    a = tl.load(a_ptr + off, mask=ok, other=0.0).to(tl.float32)
    t = (x + a).to(t_ptr.dtype.element_ty)
    tl.store(t_ptr + off, t, mask=ok)
    tf = tl.where(ok, t.to(tl.float32), 0.0)
    mean = tl.sum(tf, axis=1) / D
    diff = tl.where(ok, tf - mean[:, None], 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(diff * diff, axis=1) / D + eps)
    y = diff * rstd[:, None]
    if HAS_W:
        y = y * tl.load(w_ptr + cols, mask=c_ok, other=0.0).to(tl.float32)[None, :]
    if HAS_B:
        y = y + tl.load(b_ptr + cols, mask=c_ok, other=0.0).to(tl.float32)[None, :]
    tl.store(n_ptr + off, y.to(n_ptr.dtype.element_ty), mask=ok)


def add_layer_norm(x: torch.Tensor, a: torch.Tensor, weight: Optional[torch.Tensor], bias: Optional[torch.Tensor],
                   eps: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(t, layer_norm(t))`` with ``t = x + a`` over the last dim, both in x's dtype.

    x and a: the same shape, dtype and device, contiguous (the callers check; anything else is
    theirs to do with torch ops). weight / bias: [D] or None, any float dtype (read as fp32)."""
    D = x.shape[-1]
    t = torch.full_like(x, float("nan")) if POISON_OUTPUTS else torch.empty_like(x)
    n = torch.full_like(x, float("nan")) if POISON_OUTPUTS else torch.empty_like(x)
    R = x.numel() // D if D else 0
    if R == 0:
        return t, n
    block_d = triton.next_power_of_2(D)
    # ~1024 elements a program ([4, 256] for HPTR): a 64-row step spreads over 16 programs
    block_r = max(1, min(16, 1024 // block_d))
    dummy = x
    _add_layer_norm_kernel[(triton.cdiv(R, block_r),)](
        x, a, weight if weight is not None else dummy, bias if bias is not None else dummy, t, n, R, D, float(eps),
        HAS_W=weight is not None, HAS_B=bias is not None, BLOCK_R=block_r, BLOCK_D=block_d,
        num_warps=4 if block_d <= 1024 else 8)
    return t, n


__all__ = ["add_layer_norm", "MAX_D"]
