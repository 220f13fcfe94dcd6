"""Fused KNARPE forward: gather, relative pose, encoding and masked online softmax in one kernel.

One program handles one query token (b, m) with all its G grouped queries and all H heads, so
each neighbour's features are loaded and its encoding rho_ij is computed once for all G*H
(query, head) rows. The contract's identities (docs/design.md) remove every per-pair D-wide
tensor:

    logit[(g,h), j] = q_gh . k_jh + q^_gh . rho_ij         q^_gh = W^k_h^T q_gh (one GEMM before)
    z[(g,h)]        = sum_j a v_jh                          (accumulated in the kernel)
    sigma[(g,h)]    = sum_j a rho_ij                        (W^v_h sigma: one GEMM after)

Both logit terms are tensor-core dots over a [GH_PAD, *] tile of rows: q enters as a
block-diagonal [GH_PAD, D] matrix (row (g,h) holds q_gh in head h's columns), so one dot with
the gathered [BLOCK_K, D] key tile gives every head's q.k at once.

The encoding is evaluated in an internal channel order (cos and sin of each angle side by side);
the launcher permutes the columns of mlp_rpe's weight to match, which changes nothing outside.

For G = 1 (one query per neighbour list) ``_knarpe_fwd_heads_kernel`` computes the same
outputs without dots: its rows are the H heads and its products fp32 reductions on the CUDA
cores, so nothing is padded to the 16 rows a dot needs.

Without ``knn=`` the selection kernel (``knn.py``) runs first (default); with
``FUSE_SELECTION`` the program instead selects its query's k nearest keys itself
(``knn.knn_topk_packed``), writes the selection (which ``return_knn`` hands back) and attends
over it in the same launch.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
import triton
import triton.language as tl
from triton.compiler.errors import CompilationError
from triton.runtime.errors import OutOfResources

from .. import ops, reference
from ..derived import derived, tracked
from ..dispatch import autotune_on, compute_dtype, graph_mode_on, interpreter_on, logger, may_keep_tensors
from ..encoding import xy_frequencies
from ..reference import to_internal_rpe_order


def internal_rpe_order(d_rpe: int, device=None) -> torch.Tensor:
    """Column permutation: internal channel c <- published channel perm[c].

    Internal order: for each angle u (d_rpe/8 of x, d_rpe/8 of y, d_rpe/4 of yaw), cos then sin.
    Published order: PE(x) = [cos.., sin..], PE(y) likewise, AE(yaw) = [cos.., sin..].
    """
    n8, n4 = d_rpe // 8, d_rpe // 4
    perm = []
    for u in range(d_rpe // 2):
        if u < n8:
            cos_c, sin_c = u, n8 + u
        elif u < n4:
            cos_c, sin_c = n4 + (u - n8), n4 + n8 + (u - n8)
        else:
            t = u - n4
            cos_c, sin_c = 2 * n4 + t, 3 * n4 + t
        perm += [cos_c, sin_c]
    return torch.tensor(perm, dtype=torch.long, device=device)


@triton.jit
def sincos(angle):
    """(cos, sin) of fp32 angles with one shared range reduction and two short polynomials.

    tl.cos / tl.sin are libdevice's cosf / sinf, and each call inlines, beside its fast path, a
    slow path for |x| > 105615 (Payne-Hanek, with a local-memory array): ~80 instructions of code
    per element, the registers it needs, and 25-odd executed per element even on the fast path.
    An encoding tile has tens of elements per thread, so that was most of each loop iteration
    (sm_90 SASS: 6369 of the heads kernel's instructions per iteration before, 1850 after).

    Here q = round(x 2/pi) and r = x - q pi/2 (|r| <= pi/4; pi/2 in three parts whose first two
    have few significant bits, so q * part is exact in fp32 without an FMA too, as under the
    interpreter), then minimax polynomials on [-pi/4, pi/4] (cephes' sinf / cosf coefficients)
    and the quadrant q mod 4 swaps and negates them. Error vs float64 sin / cos of the fp32
    angle: <= 1e-7 absolute for |x| <= 1e4 (the encoding's range: metres times frequencies
    <= 1, yaw times <= d_rpe / 4), 1e-6 at 1e5 (interpreter); torch's fp32 sin: 4e-8.
    """
    q = tl.floor(angle * 0.6366197723675814 + 0.5)
    r = tl.fma(q, -1.5703125, angle)
    r = tl.fma(q, -4.837512969970703125e-4, r)
    r = tl.fma(q, -7.54978995489188216e-8, r)
    z = r * r
    s = r + r * z * (-1.6666654611e-1 + z * (8.3321608736e-3 + z * -1.9515295891e-4))
    c = 1.0 - 0.5 * z + z * z * (4.166664568298827e-2 + z * (-1.388731625493765e-3 + z * 2.443315711809948e-5))
    n = q.to(tl.int32)
    odd = (n & 1) != 0
    sin_v = tl.where(odd, c, s)
    cos_v = tl.where(odd, s, c)
    sin_v = tl.where((n & 2) != 0, -sin_v, sin_v)
    cos_v = tl.where(((n + 1) & 2) != 0, -cos_v, cos_v)
    return cos_v, sin_v


# Whether this module's kernels are compiled rather than interpreted; fixed at import, as triton.jit
# decides it (TRITON_INTERPRET)
KERNELS_COMPILED = tl.constexpr(not triton.knobs.runtime.interpret)


@triton.jit
def computed_once(x):
    """x itself, through an identity the compiler may not duplicate (fp32 tensors, compiled kernels).

    The tensor-core kernels use one encoding tile as two dot operands (rho^T for the logits, rho
    for sigma, and in the backward for da and dq-hat as well). Triton 3.6 rematerialised the whole
    encoding chain, pose loads and sin / cos, once per operand layout instead of converting one
    tile through shared memory (sm_90, G = 6 forward: every angle evaluated 3 times on 8 warps,
    3907 loop instructions per 32-neighbour chunk). An op with side effects (``is_pure=False``)
    cannot be rematerialised, so the chain runs once and its result is converted. The
    interpreter has no inline assembly and computes every element once anyway."""
    if KERNELS_COMPILED and x.dtype == tl.float32:
        x = tl.inline_asm_elementwise("mov.b32 $0, $1;", "=r,r", [x], dtype=tl.float32, is_pure=False, pack=1)
    return x


@triton.jit
def round_to(x, dtype: tl.constexpr):
    """``x.to(dtype)``, through fp32 when x is fp64 and dtype narrower: the encodings of fp64 poses
    rounded for 16-bit dots. (Session 32: the direct fp64 -> bf16 cast is wrong under the
    interpreter, rel err ~0.5 against the reference with fp64 poses and bf16 features; fp16 was
    right. Whether compiled kernels share it is untested: the GPU tests ran fp32 poses only.)"""
    if x.dtype == tl.float64 and dtype != tl.float64 and dtype != tl.float32:
        x = x.to(tl.float32)
    return x.to(dtype)


@triton.jit
def cos_sin(angle):
    """(cos, sin): sincos for fp32, libdevice for fp64 (poses given in fp64 keep fp64 accuracy)."""
    if angle.dtype == tl.float64:
        return tl.cos(angle), tl.sin(angle)
    else:
        return sincos(angle)


@triton.jit
def rpe_cols(rx, ry, ryaw, f_xy_ptr, U0, D_RPE: tl.constexpr, UC: tl.constexpr, BLOCK_K: tl.constexpr,
             GEO: tl.constexpr):
    """Channels 2 U0 .. 2 (U0 + UC) of the RPE of BLOCK_K relative poses (internal order, angles
    U0 .. U0 + UC): [BLOCK_K, 2 UC] (GEO). Channels past d_rpe hold finite garbage; callers zero
    their weights."""
    N8: tl.constexpr = D_RPE // 8
    N4: tl.constexpr = D_RPE // 4
    u = U0 + tl.arange(0, UC)
    f_xy = tl.load(f_xy_ptr + (u % N8), mask=u < N4, other=0.0)
    freq = tl.where(u < N4, f_xy, (u - N4 + 1).to(GEO))
    src = tl.where((u < N8)[None, :], rx[:, None], tl.where((u < N4)[None, :], ry[:, None], ryaw[:, None]))
    angle = src * freq[None, :]
    cos_a, sin_a = cos_sin(angle)
    return tl.reshape(tl.join(cos_a, sin_a), (BLOCK_K, 2 * UC))


@triton.jit
def rpe_tile(rx, ry, ryaw, f_xy_ptr, D_RPE: tl.constexpr, U_PAD: tl.constexpr, BLOCK_K: tl.constexpr,
             GEO: tl.constexpr):
    """RPE of BLOCK_K relative poses in the internal channel order -> [BLOCK_K, 2 * U_PAD] (GEO)."""
    return rpe_cols(rx, ry, ryaw, f_xy_ptr, 0, D_RPE, U_PAD, BLOCK_K, GEO)


@triton.jit
def query_frame(q_pose_ptr, row):
    """Pose of query row ``row`` and its yaw's cos, sin, in the poses' dtype (fp32, or fp64 for
    fp64 poses, as the reference). Forward and backward both start from it."""
    qx = tl.load(q_pose_ptr + row * 3 + 0)
    qy = tl.load(q_pose_ptr + row * 3 + 1)
    qyaw = tl.load(q_pose_ptr + row * 3 + 2)
    cos_q, sin_q = cos_sin(qyaw)
    return qx, qy, qyaw, cos_q, sin_q


@triton.jit
def neighbour_poses(start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_pose_base,
                    qx, qy, qyaw, cos_q, sin_q, HAS_INVALID: tl.constexpr, BLOCK_K: tl.constexpr):
    """Slots start .. start + BLOCK_K of one query's selection: (j, valid, nbr, rx, ry, ryaw), the
    neighbours' poses in the query's frame (poses' dtype). A slot is valid if it is in range,
    unmasked, points inside kv, its key is not padding (HAS_INVALID) and its relative pose is
    finite; invalid slots read nothing, point at key 0 and get a zero pose."""
    j = start + tl.arange(0, BLOCK_K)
    j_ok = j < K
    nbr = tl.load(idx_ptr + row * K + j, mask=j_ok, other=0).to(tl.int64)
    valid = j_ok & (tl.load(masked_ptr + row * K + j, mask=j_ok, other=1) == 0)
    valid = valid & (nbr >= 0) & (nbr < N)  # never read outside kv, whatever idx holds
    nbr = tl.where(valid, nbr, 0)
    if HAS_INVALID:
        valid = valid & (tl.load(kv_invalid_ptr + pid_b * N + nbr, mask=valid, other=1) == 0)

    kx = tl.load(kv_pose_base + nbr * 3 + 0, mask=valid, other=0.0)
    ky = tl.load(kv_pose_base + nbr * 3 + 1, mask=valid, other=0.0)
    kyaw = tl.load(kv_pose_base + nbr * 3 + 2, mask=valid, other=0.0)
    dx = kx - qx
    dy = ky - qy
    rx = cos_q * dx + sin_q * dy
    ry = cos_q * dy - sin_q * dx
    ryaw = kyaw - qyaw
    # a neighbour whose relative pose is not finite (e.g. a NaN yaw) is masked out
    valid = valid & (tl.abs(rx) < float("inf")) & (tl.abs(ry) < float("inf")) & (tl.abs(ryaw) < float("inf"))
    rx = tl.where(valid, rx, 0.0)
    ry = tl.where(valid, ry, 0.0)
    ryaw = tl.where(valid, ryaw, 0.0)
    return j, valid, nbr, rx, ry, ryaw


@triton.jit
def neighbour_rows(start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_pose_base,
                   f_xy_ptr, qx, qy, qyaw, cos_q, sin_q, HAS_INVALID: tl.constexpr,
                   D_RPE: tl.constexpr, U_PAD: tl.constexpr, BLOCK_K: tl.constexpr):
    """neighbour_poses and their encodings: (j, valid, nbr, rho [BLOCK_K, R_PAD] in the poses'
    dtype; invalid slots have the rho of a zero pose). The forward and the backward read a
    selection through this one function, so both see the same neighbours and encodings."""
    j, valid, nbr, rx, ry, ryaw = neighbour_poses(start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr,
                                                  kv_pose_base, qx, qy, qyaw, cos_q, sin_q, HAS_INVALID, BLOCK_K)
    rho = rpe_tile(rx, ry, ryaw, f_xy_ptr, D_RPE, U_PAD, BLOCK_K, qx.dtype)
    return j, valid, nbr, rho


@triton.jit
def neighbour_chunk(start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_base, kv_pose_base,
                    f_xy_ptr, qx, qy, qyaw, cos_q, sin_q, d, d_ok, kv_row, HAS_INVALID: tl.constexpr,
                    V_COL: tl.constexpr, D_RPE: tl.constexpr, U_PAD: tl.constexpr, BLOCK_K: tl.constexpr):
    """neighbour_rows plus the neighbours' k and v tiles [BLOCK_K, D_PAD] (zeros for invalid slots;
    kv_proj rows ``kv_row`` apart, 2 D when contiguous; v from column V_COL: D, or 0 where k and v
    are one tensor, v33's absorbed projections): returns (j, valid, nbr, rho, k_tile, v_tile)."""
    j, valid, nbr, rho = neighbour_rows(start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr,
                                        kv_pose_base, f_xy_ptr, qx, qy, qyaw, cos_q, sin_q, HAS_INVALID,
                                        D_RPE, U_PAD, BLOCK_K)
    kv_off = nbr[:, None] * kv_row + d[None, :]
    kv_mask = valid[:, None] & d_ok[None, :]
    k_tile = tl.load(kv_base + kv_off, mask=kv_mask, other=0.0)
    v_tile = tl.load(kv_base + kv_off + V_COL, mask=kv_mask, other=0.0)
    return j, valid, nbr, rho, k_tile, v_tile


@triton.jit
def head_tile(kv_base, nbr, valid, col0, dh, kv_row):
    """Columns col0 + dh of the neighbours' kv_proj rows (row stride ``kv_row``, 2 D when
    contiguous): [BLOCK_K, DH], zeros for invalid slots. One head's k (col0 = h DH) or v (col0 =
    D + h DH)."""
    return tl.load(kv_base + nbr[:, None] * kv_row + col0 + dh[None, :], mask=valid[:, None], other=0.0)


@triton.jit
def head_rows(r_g, r_h, ok, d, d_ok, g_row, DH: tl.constexpr, COMPACT: tl.constexpr):
    """(offsets within one query's [G, D] block, mask) of the (group, head) rows' tiles of a
    [G, D] tensor (q, z, dz, dq) whose g rows are ``g_row`` apart (D when contiguous): COMPACT
    [GH_PAD, DH], row (g, h) = head h's columns of g; else block-diagonal [GH_PAD, D_PAD], row
    (g, h) = all of g's columns, masked to head h's. Rows where ``ok`` is False are masked."""
    if COMPACT:
        dh = tl.arange(0, DH)
        return r_g[:, None] * g_row + r_h[:, None] * DH + dh[None, :], ok[:, None]
    else:
        return r_g[:, None] * g_row + d[None, :], ok[:, None] & d_ok[None, :] & ((d[None, :] // DH) == r_h[:, None])


@triton.jit
def store_or_add(ptr, value, mask, ADD: tl.constexpr):
    """``tl.store``, or with ADD a relaxed ``tl.atomic_add``: an fp32 output that several programs
    share (the split neighbour lists' dq and dq-hat)."""
    if ADD:
        tl.atomic_add(ptr, value, mask=mask, sem="relaxed")
    else:
        tl.store(ptr, value, mask=mask)


@triton.jit
def store_head_rows(ptr, acc, r_g, r_h, r_ok, d, d_ok, G: tl.constexpr, G_PAD: tl.constexpr, D: tl.constexpr,
                    DH: tl.constexpr, ACC: tl.constexpr, COMPACT: tl.constexpr, ADD: tl.constexpr):
    """Store per-row accumulators of a [G, D] output (z, dq) at ``ptr`` (one query's block):
    COMPACT rows go to their head's columns; block-diagonal rows keep their own head's columns
    and the rows of one g are summed by a 0/1 selection dot (exact in ieee precision). ADD:
    atomically add them instead (``store_or_add``)."""
    if COMPACT:
        off, mask = head_rows(r_g, r_h, r_ok, d, d_ok, D, DH, COMPACT)
        store_or_add(ptr + off, acc, mask, ADD)
    else:
        acc = tl.where((d[None, :] // DH) == r_h[:, None], acc, 0.0)
        g_out = tl.arange(0, G_PAD)
        pick = ((r_g[None, :] == g_out[:, None]) & r_ok[None, :]).to(ACC)  # [G_PAD, GH_PAD]
        out = tl.dot(pick, acc, input_precision="ieee")  # [G_PAD, D_PAD]
        store_or_add(ptr + g_out[:, None] * D + d[None, :], out, (g_out[:, None] < G) & d_ok[None, :], ADD)


@triton.jit
def mma(a, b, PRECISION: tl.constexpr, UPCAST: tl.constexpr):
    """tl.dot with fp32 accumulation. UPCAST feeds 16-bit operands as fp32: the same products
    (bf16 and fp16 values are exact in fp32); ``dot_upcast`` says when."""
    if UPCAST:
        return tl.dot(a.to(tl.float32), b.to(tl.float32), input_precision="ieee")
    return tl.dot(a, b, input_precision=PRECISION)


@triton.jit
def chunked_row_dots(a_ptr, ahat_ptr, b_ptr, bhat_ptr, row, kv_base, nbr, valid, rx, ry, ryaw, f_xy_ptr,
                     r, r_g, r_h, rows_ok, a_row, ahat_row, kv_row, v_col, G: tl.constexpr, H: tl.constexpr,
                     DH: tl.constexpr, D_RPE: tl.constexpr, U_PAD: tl.constexpr, GH_PAD: tl.constexpr, BLOCK_K: tl.constexpr,
                     CHUNK: tl.constexpr, ACC: tl.constexpr, SECOND: tl.constexpr, PRECISION: tl.constexpr):
    """Per (group, head) row and neighbour: a . k_j + ahat . rho_j [GH_PAD, BLOCK_K] (the logits:
    a = q, ahat = q-hat), and with SECOND also b . v_j + bhat . rho_j (the backward's da: b = dz,
    bhat = dsigma; else zeros). a, b are [G, D] per query (row (g, h) takes head h's columns),
    ahat, bhat [G, H, d_rpe]; rows outside ``rows_ok`` read nothing and give 0. ``a_row`` and
    ``ahat_row`` are the strides of a's and ahat's (query, group) rows (D and H d_rpe when
    contiguous; larger when both are column ranges of one projection); b and bhat are contiguous;
    ``kv_row`` the stride of kv_proj's rows (2 D when contiguous), ``v_col`` where v starts in them
    (D; 0 for v33's shared key tokens).

    As "ieee" dots over CHUNK columns at a time. Triton lowers an "ieee" dot to FMAs that give
    each thread whole rows of A and columns of B over all of K, so whole-width dots (K = D = 256,
    K = d_rpe = 256) needed ~800 registers a thread and spilled nearly everything (sm_90: 32
    registers and a 5-14 KB stack in every fp32 G = 6 forward variant). Here each dot has K =
    CHUNK: the per-query rows are re-read a chunk at a time (L1 hits), k / v in CHUNK-column
    pieces of the neighbours' rows, the encoding a piece at a time (rpe_cols). Same products.
    PRECISION is the kernel's DOT_PRECISION: "ieee", or v34's 3xTF32 / tf32 (``fma_dot_chunk``).
    """
    D: tl.constexpr = H * DH
    UC: tl.constexpr = CHUNK // 2  # angles per encoding chunk (cos and sin of each)
    cc = tl.arange(0, CHUNK)
    x = tl.zeros((GH_PAD, BLOCK_K), ACC)
    y = tl.zeros((GH_PAD, BLOCK_K), ACC)
    for hh in tl.static_range(H):
        head_ok = (rows_ok & (r_h == hh))[:, None]
        for c0 in tl.static_range(0, DH, CHUNK):
            col = hh * DH + c0 + cc
            kv_off = nbr[:, None] * kv_row + col[None, :]
            k_c = tl.load(kv_base + kv_off, mask=valid[:, None], other=0.0)
            a_c = tl.load(a_ptr + (row * G + r_g[:, None]) * a_row + col[None, :], mask=head_ok, other=0.0)
            x += tl.dot(a_c.to(k_c.dtype), tl.trans(k_c), input_precision=PRECISION)
            if SECOND:
                v_c = tl.load(kv_base + kv_off + v_col, mask=valid[:, None], other=0.0)
                b_c = tl.load(b_ptr + row * (G * D) + r_g[:, None] * D + col[None, :], mask=head_ok, other=0.0)
                y += tl.dot(b_c.to(v_c.dtype), tl.trans(v_c), input_precision=PRECISION)
    for u0 in tl.static_range(0, U_PAD, UC):
        ch = 2 * u0 + cc
        hat_off = row * (G * H * D_RPE) + r[:, None] * D_RPE + ch[None, :]
        hat_ok = rows_ok[:, None] & (ch < D_RPE)[None, :]
        ahat_off = (row * G + r_g[:, None]) * ahat_row + r_h[:, None] * D_RPE + ch[None, :]
        ahat_c = tl.load(ahat_ptr + ahat_off, mask=hat_ok, other=0.0)
        rho_c = rpe_cols(rx, ry, ryaw, f_xy_ptr, u0, D_RPE, UC, BLOCK_K, rx.dtype).to(ahat_c.dtype)
        x += tl.dot(ahat_c, tl.trans(rho_c), input_precision=PRECISION)
        if SECOND:
            bhat_c = tl.load(bhat_ptr + hat_off, mask=hat_ok, other=0.0)
            y += tl.dot(bhat_c.to(rho_c.dtype), tl.trans(rho_c), input_precision=PRECISION)
    return x, y


@triton.jit
def dropout_keep(seed, row, r, j, K, GH_PAD: tl.constexpr, dropout_p):
    """Kept pairs of query row ``row``: (group, head) rows ``r`` x slots ``j`` (broadcastable
    index tensors, either orientation). Every forward and backward kernel draws its mask here,
    so the backward regenerates exactly the forward's."""
    offs = (row * GH_PAD + r) * K + j
    return tl.rand(seed, offs.to(tl.int32)) >= dropout_p


@triton.jit
def _dropout_mask_kernel(seed_ptr, keep_ptr, K, dropout_p, GH: tl.constexpr, GH_PAD: tl.constexpr,
                         BLOCK_K: tl.constexpr):
    """keep[row, r, j] (int8) for query row ``row`` = b * M + m: the mask the kernels draw."""
    row = tl.program_id(0).to(tl.int64)
    seed = tl.load(seed_ptr)
    r = tl.arange(0, GH_PAD)
    for start in range(0, K, BLOCK_K):
        j = start + tl.arange(0, BLOCK_K)
        keep = dropout_keep(seed, row, r[:, None], j[None, :], K, GH_PAD, dropout_p)
        tl.store(keep_ptr + (row * GH + r[:, None]) * K + j[None, :], keep.to(tl.int8),
                 mask=(r[:, None] < GH) & (j[None, :] < K))


def dropout_keep_mask(seed_t, B: int, M: int, G: int, H: int, K: int, dropout_p: float, dtype, device):
    """The kernels' dropout mask of a call, bool [B, M, G, H, K] (True = kept), for the torch
    fallback of the core: forward and backward then drop exactly the pairs the kernels would."""
    keep = torch.empty((B, M, G, H, K), dtype=torch.int8, device=device)
    if keep.numel():
        _dropout_mask_kernel[(B * M,)](seed_t, keep, K, float(dropout_p), GH=G * H, GH_PAD=rows_pad(G, H, dtype),
                                       BLOCK_K=32)
    return keep.view(torch.bool)


@triton.jit
def heads_chunk(rho, k_tile, v_tile, q3, qhat_t, q_ptr, H: tl.constexpr, DH: tl.constexpr,
                BLOCK_K: tl.constexpr, ACC: tl.constexpr):
    """The heads kernels' (G = 1) view of one neighbour chunk, shared by forward and backward:
    rho rounded to the inputs' dtype (as the dot kernels see it), k and v as [BLOCK_K, H, DH],
    and the logits [BLOCK_K, H] = q_h . k_jh + q^_h . rho_j, all in ACC.

    Per-head encoding operands are [R_PAD, H] (qhat_t, and the backward's) and their products
    [BLOCK_K, R_PAD, H]: the channels then spread over the lanes and warps and the heads stay in
    registers, so each encoding element is computed by one thread. As [BLOCK_K, H, R_PAD] (the
    layout of k3), 4 lanes per head group held the same encoding and each computed it (sm_90
    SASS: 32 angles per thread per 8-neighbour chunk instead of 8; loop 1850 -> 1426 instructions).
    """
    rho_c = round_to(rho, q_ptr.dtype.element_ty).to(ACC)  # [BLOCK_K, R_PAD]
    k3 = tl.reshape(k_tile, (BLOCK_K, H, DH)).to(ACC)
    v3 = tl.reshape(v_tile, (BLOCK_K, H, DH)).to(ACC)
    logits = tl.sum(k3 * q3[None, :, :], axis=2) + tl.sum(rho_c[:, :, None] * qhat_t[None, :, :], axis=1)
    return rho_c, k3, v3, logits


def _knarpe_fwd_kernel(
    q_ptr, qhat_ptr, kv_ptr, q_pose_ptr, kv_pose_ptr, idx_ptr, masked_ptr,
    kv_invalid_ptr, dist_limit_ptr, f_xy_ptr,
    z_ptr, sigma_ptr, lse_ptr, asum_ptr,
    M, N, K, dist_limit_value, dropout_p, seed_ptr, split_len, q_row, qhat_row,
    KV_ROW: tl.constexpr, V_COL: tl.constexpr, G: tl.constexpr, H: tl.constexpr, DH: tl.constexpr,
    D_PAD: tl.constexpr,
    D_RPE: tl.constexpr, U_PAD: tl.constexpr, GH_PAD: tl.constexpr, G_PAD: tl.constexpr,
    BLOCK_K: tl.constexpr, KP: tl.constexpr, BLOCK_N: tl.constexpr,
    FUSED_KNN: tl.constexpr, HAS_INVALID: tl.constexpr, LIMIT_MODE: tl.constexpr,
    DROPOUT: tl.constexpr, DOT_PRECISION: tl.constexpr, DOT_UPCAST: tl.constexpr, ACC: tl.constexpr,
    EXACT_D2: tl.constexpr, COMPACT: tl.constexpr, DOT_CHUNK: tl.constexpr, WIDE_CHUNKS: tl.constexpr,
):
    """The core for any G: rows are the (group, head) pairs r = g H + h, the products tensor-core
    dots. COMPACT (d_head a power of two): row (g, h) holds only its own head's d_head columns of q
    and of the v accumulator, and the k / v dots run per head on [BLOCK_K, d_head] tiles, instead
    of block-diagonal [rows, D] operands and accumulators of which 1/H is used (registers: the
    G = 6 kernel spills with the block-diagonal ones). DOT_CHUNK > 0 ("ieee" fp32 / fp64 dots,
    on the FMA units): the logits as dots over DOT_CHUNK columns at a time (chunked_row_dots).
    q_row / qhat_row / KV_ROW: strides of q's and q-hat's (query, group) rows and of kv_proj's
    rows (``query_row_strides``, ``key_row_stride``; KV_ROW a constant: it scales every
    neighbour's address in the loop). V_COL: the column of kv's rows where v starts, D, or 0
    where k and v are the same key tokens (v33, ``absorbed.py``: raw tokens, possibly fp32
    under autocast, rounded to the queries' dtype as they are loaded, as a host cast would).
    WIDE_CHUNKS (``wide_chunks``): the launch may take BLOCK_K = WIDE_BLOCK_K (a launch-config
    class, in the autotune key; the body does not read it).
    """
    D: tl.constexpr = H * DH
    R_PAD: tl.constexpr = 2 * U_PAD  # padded encoding width
    pid_m = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    pid_s = tl.program_id(2)  # which split of the neighbour list (flash-decoding); 0 without splits
    row = pid_b * M + pid_m  # (b, m) as one int64 index
    out_row = pid_s.to(tl.int64) * (tl.num_programs(1).to(tl.int64) * M) + row  # row of this split's outputs

    # ---- per-query constants -------------------------------------------------------------
    r = tl.arange(0, GH_PAD)  # row (g, h) = g * H + h
    r_g = r // H
    r_h = r % H
    r_ok = r < G * H
    d = tl.arange(0, D_PAD)
    d_ok = d < D
    c = tl.arange(0, R_PAD)
    c_ok = c < D_RPE
    if COMPACT:
        dh = tl.arange(0, DH)  # one head's columns (head_tile)
    if DOT_CHUNK == 0:  # else chunked_row_dots reads q and q-hat a chunk at a time
        q_off, q_mask = head_rows(r_g, r_h, r_ok, d, d_ok, q_row, DH, COMPACT)
        q_rows = tl.load(q_ptr + row * (G * q_row) + q_off, mask=q_mask, other=0.0)
        qhat = tl.load(qhat_ptr + (row * G + r_g[:, None]) * qhat_row + r_h[:, None] * D_RPE + c[None, :],
                       mask=r_ok[:, None] & c_ok[None, :], other=0.0)
    qx, qy, qyaw, cos_q, sin_q = query_frame(q_pose_ptr, row)
    kv_base = kv_ptr + pid_b * N * KV_ROW
    kv_pose_base = kv_pose_ptr + pid_b * N * 3

    if FUSED_KNN:
        # ---- neighbour selection for this query, written where return_knn reads it -------
        one = tl.arange(0, 1)
        best = knn_topk_packed(tl.zeros((1,), tl.float32) + qx.to(tl.float32),
                               tl.zeros((1,), tl.float32) + qy.to(tl.float32),
                               kv_pose_base, kv_invalid_ptr + pid_b * N, N, K, 3, 1, 1,
                               HAS_INVALID, KP, BLOCK_N, EXACT_D2)
        if LIMIT_MODE == 2:
            lim = tl.load(dist_limit_ptr + row + one).to(tl.float32)
        else:
            lim = tl.zeros((1,), tl.float32) + dist_limit_value
        sel, empty_slot = knn_decode(best, N, lim * tl.abs(lim), LIMIT_MODE != 0)
        slot = tl.arange(0, KP)
        tl.store(idx_ptr + row * K + slot, tl.reshape(sel, (KP,)), mask=slot < K)
        tl.store(masked_ptr + row * K + slot, tl.reshape(empty_slot, (KP,)).to(tl.int8), mask=slot < K)
        tl.debug_barrier()  # the attention loop below re-reads the selection chunk by chunk

    # ---- online softmax over the neighbours, BLOCK_K at a time ---------------------------
    m_i = tl.full((GH_PAD,), -float("inf"), ACC)
    l_i = tl.zeros((GH_PAD,), ACC)
    kept = tl.zeros((GH_PAD,), ACC)  # sum of kept (post-dropout) unnormalised weights
    if COMPACT:
        acc_v = tl.zeros((GH_PAD, DH), ACC)
    else:
        acc_v = tl.zeros((GH_PAD, D_PAD), ACC)
    acc_r = tl.zeros((GH_PAD, R_PAD), ACC)
    if DROPOUT:
        seed = tl.load(seed_ptr)  # a device tensor: no host sync, a new draw per CUDA-graph replay
    # split_len is a multiple of every BLOCK_K, so no chunk straddles two splits
    for start in range(pid_s * split_len, tl.minimum(pid_s * split_len + split_len, K), BLOCK_K):
        if DOT_CHUNK > 0:
            j, valid, nbr, rx, ry, ryaw = neighbour_poses(
                start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_pose_base,
                qx, qy, qyaw, cos_q, sin_q, HAS_INVALID, BLOCK_K)
            logits, _ = chunked_row_dots(q_ptr, qhat_ptr, q_ptr, qhat_ptr, row, kv_base, nbr, valid, rx, ry, ryaw,
                                         f_xy_ptr, r, r_g, r_h, r_ok, q_row, qhat_row, KV_ROW, V_COL, G, H, DH, D_RPE,
                                         U_PAD,
                                         GH_PAD, BLOCK_K, DOT_CHUNK, ACC, False, DOT_PRECISION)
            rho_c = round_to(rpe_tile(rx, ry, ryaw, f_xy_ptr, D_RPE, U_PAD, BLOCK_K, qx.dtype), q_ptr.dtype.element_ty)
            if not COMPACT:
                v_tile = tl.load(kv_base + nbr[:, None] * KV_ROW + V_COL + d[None, :],
                                 mask=valid[:, None] & d_ok[None, :], other=0.0).to(q_ptr.dtype.element_ty)
        elif COMPACT:
            j, valid, nbr, rho = neighbour_rows(
                start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_pose_base, f_xy_ptr,
                qx, qy, qyaw, cos_q, sin_q, HAS_INVALID, D_RPE, U_PAD, BLOCK_K)
            rho_c = round_to(computed_once(rho), qhat.dtype)  # the dtype of the dots
            logits = mma(qhat, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)  # [GH_PAD, BLOCK_K]
            for hh in tl.static_range(H):  # each row keeps the product with its own head's keys
                k_h = head_tile(kv_base, nbr, valid, hh * DH, dh, KV_ROW).to(q_rows.dtype)
                logits += tl.where((r_h == hh)[:, None], mma(q_rows, tl.trans(k_h), DOT_PRECISION, DOT_UPCAST), 0.0)
        else:
            j, valid, nbr, rho, k_tile, v_tile = neighbour_chunk(
                start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_base, kv_pose_base, f_xy_ptr,
                qx, qy, qyaw, cos_q, sin_q, d, d_ok, KV_ROW, HAS_INVALID, V_COL, D_RPE, U_PAD, BLOCK_K)
            k_tile = k_tile.to(q_rows.dtype)  # (the same dtype but for v33's fp32 key tokens)
            v_tile = v_tile.to(q_rows.dtype)
            rho_c = round_to(computed_once(rho), qhat.dtype)  # the dtype of the dots
            logits = mma(q_rows, tl.trans(k_tile), DOT_PRECISION, DOT_UPCAST)
            logits += mma(qhat, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)  # [GH_PAD, BLOCK_K]
        logits = tl.where(valid[None, :], logits, -float("inf"))

        m_new = tl.maximum(m_i, tl.max(logits, axis=1))
        m_safe = tl.where(m_new == -float("inf"), 0.0, m_new)
        p = tl.exp(logits - m_safe[:, None])
        scale = tl.exp(m_i - m_safe)
        l_i = l_i * scale + tl.sum(p, axis=1)
        if DROPOUT:
            keep = dropout_keep(seed, row, r[:, None], j[None, :], K, GH_PAD, dropout_p)
            p = tl.where(keep, p / (1.0 - dropout_p), 0.0)
        kept = kept * scale + tl.sum(p, axis=1)
        acc_v = acc_v * scale[:, None]
        if COMPACT:
            for hh in tl.static_range(H):  # rows of head hh take that head's values
                v_h = head_tile(kv_base, nbr, valid, V_COL + hh * DH, dh, KV_ROW).to(q_ptr.dtype.element_ty)
                p_h = tl.where((r_h == hh)[:, None], p, 0.0).to(v_h.dtype)
                acc_v += mma(p_h, v_h, DOT_PRECISION, DOT_UPCAST)
        else:
            acc_v += mma(p.to(v_tile.dtype), v_tile, DOT_PRECISION, DOT_UPCAST)
        acc_r = acc_r * scale[:, None] + mma(p.to(rho_c.dtype), rho_c, DOT_PRECISION, DOT_UPCAST)
        m_i = m_new

    # ---- epilogue: normalise, keep each row's own head, store ----------------------------
    has_nbr = l_i > 0.0
    inv_l = tl.where(has_nbr, 1.0 / tl.where(has_nbr, l_i, 1.0), 0.0)
    acc_v = acc_v * inv_l[:, None]
    acc_r = acc_r * inv_l[:, None]
    store_head_rows(z_ptr + out_row * (G * D), acc_v, r_g, r_h, r_ok, d, d_ok, G, G_PAD, D, DH, ACC, COMPACT, False)
    tl.store(sigma_ptr + out_row * (G * H * D_RPE) + r[:, None] * D_RPE + c[None, :], acc_r,
             mask=r_ok[:, None] & c_ok[None, :])
    lse = tl.where(has_nbr, m_i + tl.log(tl.where(has_nbr, l_i, 1.0)), -float("inf"))
    tl.store(lse_ptr + out_row * (G * H) + r, lse, mask=r_ok)
    tl.store(asum_ptr + out_row * (G * H) + r, kept * inv_l, mask=r_ok)


def _knarpe_fwd_heads_kernel(
    q_ptr, qhat_ptr, kv_ptr, q_pose_ptr, kv_pose_ptr, idx_ptr, masked_ptr, f_xy_ptr,
    z_ptr, sigma_ptr, lse_ptr, asum_ptr,
    M, N, K, dropout_p, seed_ptr, split_len, q_row, qhat_row,
    KV_ROW: tl.constexpr, H: tl.constexpr, DH: tl.constexpr, D_RPE: tl.constexpr, U_PAD: tl.constexpr,
    GH_PAD: tl.constexpr, BLOCK_K: tl.constexpr, DROPOUT: tl.constexpr, ACC: tl.constexpr,
    MANY_PROGRAMS: tl.constexpr,
):
    """The same core for G = 1 (one query per neighbour list), without tensor-core dots.

    With one query the dots above would have H useful rows out of >= 16 (4 of 16 for HPTR) and
    block-diagonal accumulators [rows, D] of which 1/H is used: the kernel spends its registers
    on padding and spills (v2: 0.8 ms for intra-map). Here the rows are the H heads, the
    products are [BLOCK_K, H, DH] and [BLOCK_K, H, d_rpe] reductions on the CUDA cores in fp32,
    and the accumulators hold exactly [H, DH] and [d_rpe, H]. H and DH are powers of two.
    Outputs, split layout and dropout offsets are those of _knarpe_fwd_kernel. MANY_PROGRAMS
    (unused in the body) is the autotuner's grid class (``many_programs``).
    """
    D: tl.constexpr = H * DH
    R_PAD: tl.constexpr = 2 * U_PAD
    pid_m = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    pid_s = tl.program_id(2)
    row = pid_b * M + pid_m
    out_row = pid_s.to(tl.int64) * (tl.num_programs(1).to(tl.int64) * M) + row

    h = tl.arange(0, H)
    dh = tl.arange(0, DH)
    d = tl.arange(0, D)
    d_ok = d < D
    c = tl.arange(0, R_PAD)
    c_ok = c < D_RPE
    q3 = tl.load(q_ptr + row * q_row + h[:, None] * DH + dh[None, :]).to(ACC)  # [H, DH]
    qhat_t = tl.load(qhat_ptr + row * qhat_row + h[None, :] * D_RPE + c[:, None], mask=c_ok[:, None],
                     other=0.0).to(ACC)  # [R_PAD, H]
    qx, qy, qyaw, cos_q, sin_q = query_frame(q_pose_ptr, row)
    kv_base = kv_ptr + pid_b * N * KV_ROW
    kv_pose_base = kv_pose_ptr + pid_b * N * 3

    m_i = tl.full((H,), -float("inf"), ACC)
    l_i = tl.zeros((H,), ACC)
    kept = tl.zeros((H,), ACC)
    acc_v = tl.zeros((H, DH), ACC)
    # sigma's accumulator as [1, R_PAD, H], the layout of its per-chunk product: as [R_PAD, H],
    # Triton 3.6 carried it in the layout of the rescale factor (the logits'), each thread holding
    # all R_PAD rows of its head and 8 lanes the same copy (sm_90: BLOCK_K = 2 on one warp 72 regs
    # + 1480 B spilled, 1901 loop instructions; as [1, R_PAD, H]: 208 regs, no spill, 886)
    acc_r = tl.zeros((1, R_PAD, H), ACC)
    if DROPOUT:
        seed = tl.load(seed_ptr)
    for start in range(pid_s * split_len, tl.minimum(pid_s * split_len + split_len, K), BLOCK_K):
        j, valid, nbr, rho, k_tile, v_tile = neighbour_chunk(
            start, row, K, N, pid_b, idx_ptr, masked_ptr, f_xy_ptr, kv_base, kv_pose_base, f_xy_ptr,
            qx, qy, qyaw, cos_q, sin_q, d, d_ok, KV_ROW, False, D, D_RPE, U_PAD, BLOCK_K)
        rho_c, k3, v3, logits = heads_chunk(rho, k_tile, v_tile, q3, qhat_t, q_ptr, H, DH, BLOCK_K, ACC)
        logits = tl.where(valid[:, None], logits, -float("inf"))  # [BLOCK_K, H]

        m_new = tl.maximum(m_i, tl.max(logits, axis=0))
        m_safe = tl.where(m_new == -float("inf"), 0.0, m_new)
        p = tl.exp(logits - m_safe[None, :])
        scale = tl.exp(m_i - m_safe)
        l_i = l_i * scale + tl.sum(p, axis=0)
        if DROPOUT:
            keep = dropout_keep(seed, row, h[None, :], j[:, None], K, GH_PAD, dropout_p)
            p = tl.where(keep, p / (1.0 - dropout_p), 0.0)
        kept = kept * scale + tl.sum(p, axis=0)
        acc_v = acc_v * scale[:, None] + tl.sum(p[:, :, None] * v3, axis=0)
        acc_r = acc_r * scale[None, None, :] + tl.sum(p[:, None, :] * rho_c[:, :, None], axis=0, keep_dims=True)
        m_i = m_new

    has_nbr = l_i > 0.0
    inv_l = tl.where(has_nbr, 1.0 / tl.where(has_nbr, l_i, 1.0), 0.0)
    tl.store(z_ptr + out_row * D + h[:, None] * DH + dh[None, :], acc_v * inv_l[:, None])
    sigma = tl.reshape(acc_r, (R_PAD, H)) * inv_l[None, :]
    tl.store(sigma_ptr + out_row * (H * D_RPE) + h[None, :] * D_RPE + c[:, None], sigma,
             mask=c_ok[:, None])
    lse = tl.where(has_nbr, m_i + tl.log(tl.where(has_nbr, l_i, 1.0)), -float("inf"))
    tl.store(lse_ptr + out_row * H + h, lse)
    tl.store(asum_ptr + out_row * H + h, kept * inv_l)


_knarpe_fwd_heads_jit = triton.jit(_knarpe_fwd_heads_kernel)
# Tuned per layer shape and grid class (few programs or several waves of them), never per M or N.
# One-warp configs as in the backward, where BLOCK_K = 2 on one warp is by far the fastest
# intra-map config (session 36). Until v21 ptxas spilled them here (the accumulator layout above;
# 1480 B at (2, 1)) and the intra-map forward's best was (4, 2): 76 us against 552 at (2, 1).
_knarpe_fwd_heads_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_K": bk}, num_warps=w)
             for bk, w in ((2, 1), (4, 1), (4, 2), (8, 4), (8, 8), (16, 4), (16, 8))],
    key=["H", "DH", "D_RPE", "DROPOUT", "MANY_PROGRAMS"],
)(_knarpe_fwd_heads_jit)
INTERPRETER_HEADS_CONFIG = dict(BLOCK_K=8, num_warps=4)


def fixed_heads_config(many: bool) -> dict:
    """The heads kernels' launch config with autotuning off (KNARPE_AUTOTUNE=0), forward and
    backward alike, per grid class (``many_programs``): BLOCK_K = 2 on one warp for several waves
    of programs (intra-map: the forward 32 us against 103 at (8, 4) on the H200, session 37; the
    backward 45 against 129 on the H100, session 36), (8, 4) for the light and agent layers."""
    return dict(BLOCK_K=2, num_warps=1) if many else dict(BLOCK_K=8, num_warps=4)


def many_programs(programs: int, device: torch.device) -> bool:
    """The heads kernels' autotune grid class: True when a launch has several waves of programs
    (at least 4 per SM), as a map layer does; False for the 40-light and 64-agent layers. The
    best launch config differs between the two (session 36), and a key without it keeps whichever
    class the first call tuned for."""
    return device.type == "cuda" and programs >= 4 * sm_count(device)


def pick_kernel(tuned, jit, interpreter_config: dict, fixed_config: dict):
    """(kernel, launch config): the plain jit function with a given config under the
    interpreter or with autotuning off, else the autotuned kernel (which picks its own)."""
    if interpreter_on():
        return jit, interpreter_config
    if not autotune_on():
        return jit, fixed_config
    return tuned, {}

# Use _knarpe_fwd_heads_kernel for G = 1 (False: the tensor-core kernel for every G; A/B runs).
HEADS_KERNEL = True
# (kernel, shape key) -> why the heads kernel did not compile there; such calls use the
# tensor-core kernel (same function). Until the heads kernels have run on every GPU generation we
# support, a compiler refusal must cost speed, not the call.
HEADS_KERNEL_FAILED = {}
# The tensor-core kernel with per-head k/v dots and [rows, d_head] v accumulators (COMPACT) instead
# of block-diagonal [rows, D] ones; off until it has been timed against them (bench_ab "compact").
COMPACT_HEADS = False


def compact_heads(D: int, H: int) -> bool:
    """COMPACT for a launch of the tensor-core kernels (the first variant tried, forward and
    backward alike): the option is on and the layout can be used (``compact_possible``)."""
    return COMPACT_HEADS and compact_possible(D, H)


def compact_possible(D: int, H: int) -> bool:
    """d_head is a power of two >= 16 (a dot operand dimension)."""
    return _is_pow2(D // H) and D // H >= 16


# (kernel kind, launch key, variant) -> why that variant cannot launch on that device (the
# shared memory it needs and the device's limit); later calls with the key skip it.
TENSOR_CORE_TOO_BIG = {}
# v38 (session 51, H200, benchmarks/group_probe.py --configs at 512 agents, cores alone): the fp32
# G = 6 backward ran 3442 us in the block-diagonal layout and 2895 us in the compact one, both at
# 16 x 8 x 1 (a forced 2-stage config had fallen back to compact: 262 KiB block-diagonal on sm_90,
# 2808 us). So a G > 1 backward with fp32 "ieee" dots tries compact first (``backward_variants``);
# False: the forward's order (block-diagonal first), for A/B runs (bench_ab's "whole+pre-v38").
COMPACT_FP32_BACKWARD = True


def tensor_core_variants(D: int, H: int, dtype: torch.dtype) -> Tuple[Tuple[bool, str], ...]:
    """(COMPACT, DOT_PRECISION) of the tensor-core kernels in the order a launch tries them: the
    configured one, then the compact layout, then (fp32 under 3xTF32) FMA dots in it.

    The later ones need less shared memory per program. On sm_90 (benchmarks/compile_report.py)
    the G = 6 fp32 backward at HPTR's shapes needs 400-417 KiB in the block-diagonal layout with
    3xTF32 dots (every operand tile kept as tf32 hi and lo parts), over the 227 KiB a program may
    have; compact needs 200-225 KiB, compact with FMA dots 116-152 KiB (A100: at most 163 KiB).
    All variants compute the same function (fp32 accuracy); forward and backward may differ.
    """
    precision = _dot_precision(dtype)
    variants = [(compact_heads(D, H), precision)]
    if compact_possible(D, H):
        variants.append((True, precision))
    if precision == "tf32x3":
        variants.append((compact_possible(D, H), "ieee"))
    return tuple(dict.fromkeys(variants))


def _compact_first(variants: Tuple[Tuple[bool, str], ...]) -> Tuple[Tuple[bool, str], ...]:
    """``variants`` with the compact layout at the first variant's precision moved to the front
    (where it is one of them); the rest keep their order, so block-diagonal stays the fallback."""
    if not variants:
        return variants
    first = [v for v in variants if v == (True, variants[0][1])]
    return tuple(first + [v for v in variants if v not in first])


def backward_variants(G: int, D: int, H: int, dtype: torch.dtype) -> Tuple[Tuple[bool, str], ...]:
    """The backward tensor-core kernel's variant order: ``tensor_core_variants``'s, with the compact
    "ieee" layout moved first for G > 1 and fp32 (v38, COMPACT_FP32_BACKWARD); the block-diagonal
    one stays as its fallback. 16-bit and tf32 dots keep the forward's default order: the bf16
    G = 6 backward was 2-10 % slower compact (session 52, H100)."""
    variants = tensor_core_variants(D, H, dtype)
    if COMPACT_FP32_BACKWARD and G > 1 and dtype == torch.float32 and variants and variants[0][1] == "ieee":
        variants = _compact_first(variants)
    return variants


# v39 (session 52, H100, benchmarks/group_probe.py, cores alone, no dropout): the bf16 G = 6
# forward ran compact in 55.0 us at 64 agents (graph mode's split lists; block-diagonal 59.7) and
# 333.1 us at 512 (whole lists; 339.8); the fp32 one was 0-2 % slower compact, the bf16 backward
# 2-10 %. So a G > 1 forward with 16-bit inputs tries compact first (``forward_variants``; fp16 by
# the same kernel code, not timed); False: block-diagonal first (bench_ab's "whole+pre-v39").
COMPACT_16BIT_FORWARD = True


def forward_variants(G: int, D: int, H: int, dtype: torch.dtype) -> Tuple[Tuple[bool, str], ...]:
    """The forward tensor-core kernel's variant order: ``tensor_core_variants``'s, with the compact
    layout moved first for G > 1 and 16-bit inputs (v39, COMPACT_16BIT_FORWARD); block-diagonal
    stays as its fallback. fp32, fp64 and G = 1 keep the configured order."""
    variants = tensor_core_variants(D, H, dtype)
    if COMPACT_16BIT_FORWARD and G > 1 and dtype in (torch.bfloat16, torch.float16):
        variants = _compact_first(variants)
    return variants


class NoTensorCoreVariantFits(RuntimeError):
    """No variant of a tensor-core kernel runs for a launch key: each needs more shared memory
    than the GPU has, or Triton cannot compile it. The launchers catch it and compute that call's
    core with the torch reference instead (``torch_core_forward``,
    ``attention_bwd.torch_core_backward``)."""


# launch keys whose core already runs through the torch fallback (warned about once each)
TORCH_CORE_FALLBACK = {}


def warn_torch_core(kind: str, key, exc: Exception) -> None:
    if (kind, key) not in TORCH_CORE_FALLBACK:
        TORCH_CORE_FALLBACK[(kind, key)] = str(exc)
        logger.warning("%s; computing the %s of this call's core with the torch reference instead (per-pair "
                       "tensors: slower and more memory than the kernels; the same function)", exc, kind)


def compiler_refusal(exc: Exception) -> Optional[str]:
    """The reason, if ``exc`` is Triton refusing to compile a kernel (a CompilationError, or the
    MLIR pass manager's RuntimeError); None for anything else (CUDA errors propagate)."""
    if isinstance(exc, CompilationError) or (isinstance(exc, RuntimeError) and "PassManager" in str(exc)):
        return "does not compile: " + (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:300]
    return None


def launch_tensor_core(kind: str, key, variants, launch):
    """``launch(compact, precision)`` for the first variant the device can run; returns it.

    A variant whose compiled kernel needs more shared memory than the device has raises
    Triton's OutOfResources when it is loaded, before anything runs; one Triton cannot compile
    raises before anything runs too (session 48: the fp64 forward on sm_90). Either is
    remembered for ``key`` and the next one is tried. NoTensorCoreVariantFits, naming each
    variant's reason, if none runs: a compiler refusal costs speed, not the call."""
    refused = []
    for variant in variants:
        why = TENSOR_CORE_TOO_BIG.get((kind, key, variant))
        if why is None:
            try:
                launch(*variant)
                return variant
            except OutOfResources as exc:
                why = TENSOR_CORE_TOO_BIG[(kind, key, variant)] = str(exc).split(". ")[0]
                logger.info("the %s tensor-core kernel (compact=%s, %s dots) does not fit for %s (%s); trying "
                            "the next variant", kind, variant[0], variant[1], key, why)
            except (CompilationError, RuntimeError) as exc:
                why = compiler_refusal(exc)
                if why is None:
                    raise
                TENSOR_CORE_TOO_BIG[(kind, key, variant)] = why
                logger.warning("the %s tensor-core kernel (compact=%s, %s dots) %s, for %s; trying the next "
                               "variant", kind, variant[0], variant[1], why, key)
        refused.append(f"compact={variant[0]} {variant[1]} dots: {why}")
    raise NoTensorCoreVariantFits(f"no variant of the {kind} tensor-core kernel runs on this GPU for {key} "
                                  "(" + "; ".join(refused) + ")")


def launch_heads_kernel(kind: str, key, launch) -> bool:
    """Run ``launch()`` (a heads-kernel launch); False, with the reason logged and remembered for
    ``key``, if Triton cannot compile it."""
    if not HEADS_KERNEL or (kind, key) in HEADS_KERNEL_FAILED:
        return False
    try:
        launch()
        return True
    except (CompilationError, RuntimeError) as exc:
        reason = compiler_refusal(exc)
        if reason is None:
            raise
        HEADS_KERNEL_FAILED[(kind, key)] = reason
        logger.warning("the %s heads kernel %s, for %s; using the tensor-core kernel", kind, reason, key)
        return False


def _is_pow2(x: int) -> bool:
    return x > 0 and x & (x - 1) == 0


def on_tensor_cores(dtype: torch.dtype, precision: str) -> bool:
    """Whether the dots of a tensor-core kernel launch run on the tensor cores: 16-bit inputs, or
    fp32 inputs with tf32 / 3xTF32 dots ("ieee" fp32 and fp64 dots run on the FMA units)."""
    return dtype in (torch.bfloat16, torch.float16) or (dtype == torch.float32 and precision in ("tf32", "tf32x3"))


def fp64_geometry_block_k(config: dict, dtype: torch.dtype, precision: str, geo: torch.dtype) -> bool:
    """Whether a tensor-core forward config cannot compile: BLOCK_K = 16 with fp32 inputs on
    "ieee" dots and fp64 poses. Triton 3.6 fails there on sm_90 ("PassManager::run failed" in
    TritonGPURemoveLayoutConversions: an arith.select on the neighbours' validity given two
    layouts; compile_report's "fp64 poses" calls, session 48), at every G and for v33's absorbed
    calls; BLOCK_K = 32 compiles, and so does the backward at 16. fp64 inputs with fp64 poses
    fail at 16 and 32 alike: launch_tensor_core then computes the core with the torch reference."""
    return (config.get("BLOCK_K", 32) < 32 and geo == torch.float64 and dtype == torch.float32
            and not on_tensor_cores(dtype, precision))


def prune_tile_configs(first_arg: str, pose_arg: Optional[str] = None):
    """Autotune pruning of the tensor-core kernels' configs, by where their dots run:

    * tensor cores: no BLOCK_K = 16 variant. On sm_90 (triton 3.6) those compilations give wrong
      results (rel err ~1, every query row): bf16/fp16 on the H100 (docs/perf-notes.md, v2) and
      tf32 / 3xTF32 fp32 on the H200 (session 24: rel err 0.63 with tf32 and tf32x3 alike,
      "ieee" right). BLOCK_K = 32 was right for bf16.
    * FMA units (fp32 / fp64 "ieee"): no 4-warp variant. At HPTR's G = 6 shapes they spill 2.7-20
      KB a thread on sm_90 even with v14's chunked dots (compile-report-sm90.json), and each
      takes 10-20 s to compile: first-call autotuning time (the fp32 training step's first call
      took 98 s in session 28) for a config that cannot win.
    * ``pose_arg`` given (the forward): no config ``fp64_geometry_block_k`` rules out.
    """

    def prune(configs, named_args, **kwargs):
        dtype, precision = named_args[first_arg].dtype, kwargs.get("DOT_PRECISION", "ieee")
        if pose_arg is not None:
            geo = named_args[pose_arg].dtype
            configs = [c for c in configs if not fp64_geometry_block_k(c.kwargs, dtype, precision, geo)] or configs
        if on_tensor_cores(dtype, precision):
            return [c for c in configs if c.kwargs["BLOCK_K"] >= 32] or configs[-1:]
        return [c for c in configs if c.num_warps >= 8] or configs

    return prune


def tensor_core_config(config: dict, dtype: torch.dtype, precision: str, geo: Optional[torch.dtype] = None) -> dict:
    """A fixed (KNARPE_AUTOTUNE=0 or interpreter) launch config with BLOCK_K raised to 32 where
    the dots run on the tensor cores (prune_tile_configs), or, given the forward's pose dtype
    ``geo``, where fp64 poses meet "ieee" dots (fp64_geometry_block_k). The interpreter keeps
    its config: it computes every dot exactly."""
    if config.get("BLOCK_K", 32) < 32 and not interpreter_on() and (
            on_tensor_cores(dtype, precision) or (geo is not None and fp64_geometry_block_k(config, dtype, precision, geo))):
        return dict(config, BLOCK_K=32)
    return config


# v37 (session 50, H100, G = 6 forward cores alone, benchmarks/group_probe.py --configs): with one
# pipeline stage instead of Triton's default 3, and 64-slot chunks for 16-bit inputs, the G > 1
# forward loop has fewer instructions a neighbour (sm_90 SASS, bf16: 2866 a 32-slot chunk -> 4147 a
# 64-slot one, no spill) and ran bf16 417 -> 339 us at 512 agents and 106 -> 86 us at 64 (whole
# lists), fp32 1560 -> 1466-1475 us (16 slots). 64 slots only where a split's length is a multiple
# of them (``wide_chunks``): a chunk must not walk the next split's slots.
WIDE_BLOCK_K = 64
# v37's switch (False: the configs before it, for A/B runs: bench_ab's "whole+pre-v37")
GROUP_LAUNCH_CONFIGS = True


def wide_chunks(G: int, shared_kv: bool, geo: torch.dtype, splits: int, split_len: int) -> bool:
    """WIDE_CHUNKS of a tensor-core forward launch: a G > 1 call (the anchor decoder) with fp32 poses
    ``geo``, with whole lists or split lists whose length is a multiple of WIDE_BLOCK_K. Not v33's
    shared key tokens (not timed) nor fp64 poses (sm_90: the bf16 G = 6 kernel at 64 slots spills
    12 KB a thread there). Only such launches use v37's configs (``fixed_fwd_config``; the autotuner's
    BLOCK_K = 64 configs are pruned elsewhere, and the flag is in its key)."""
    return (GROUP_LAUNCH_CONFIGS and G > 1 and not shared_kv and geo == torch.float32
            and (splits == 1 or split_len % WIDE_BLOCK_K == 0))


def prune_wide_configs(configs, named_args, **kwargs):
    """prune_tile_configs, then: BLOCK_K = WIDE_BLOCK_K only for WIDE_CHUNKS launches on the
    tensor cores, and on the FMA units no one-stage config over more than 16 slots (fp32 G = 6 at
    32 slots, one stage: 2128 against 1466 us at 16; each fp32 compile costs first-call time)."""
    configs = prune_tile_configs("q_ptr", "q_pose_ptr")(configs, named_args, **kwargs)
    tensor_cores = on_tensor_cores(named_args["q_ptr"].dtype, kwargs.get("DOT_PRECISION", "ieee"))
    wide_ok = kwargs.get("WIDE_CHUNKS", False) and tensor_cores
    kept = [c for c in configs if (wide_ok or c.kwargs["BLOCK_K"] < WIDE_BLOCK_K)
            and (tensor_cores or c.num_stages != 1 or c.kwargs["BLOCK_K"] <= 16)]
    return kept or configs[:1]


_knarpe_fwd_jit = triton.jit(_knarpe_fwd_kernel)
# Tuned per (G, H, d_head, d_rpe, k); never per M or N, so a new scene size does not re-tune.
_knarpe_fwd_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_K": bk}, num_warps=w) for bk in (16, 32) for w in (4, 8)]
    + [triton.Config({"BLOCK_K": bk}, num_warps=8, num_stages=1) for bk in (16, 32, WIDE_BLOCK_K)],
    key=["G", "H", "DH", "D_RPE", "KP", "FUSED_KNN", "COMPACT", "DOT_PRECISION", "V_COL", "WIDE_CHUNKS"],
    prune_configs_by={"early_config_prune": prune_wide_configs},
)(_knarpe_fwd_jit)
INTERPRETER_CONFIG = dict(BLOCK_K=16, num_warps=4)


def fixed_fwd_config(dtype: torch.dtype, wide: bool = False) -> dict:
    """The KNARPE_AUTOTUNE=0 config of the tensor-core forward. Without ``wide`` (``wide_chunks``)
    the fastest correct one of the v2 per-config run (H100): BLOCK_K 16 / 8 warps for fp32 ("ieee"
    dots; tensor_core_config raises it to 32 for tf32 dots), 32 / 8 for bf16/fp16, Triton's 3
    stages. With it, v37's: one stage, and WIDE_BLOCK_K slots for bf16/fp16."""
    sixteen = dtype in (torch.bfloat16, torch.float16)
    if not wide:
        return dict(BLOCK_K=32 if sixteen else 16, num_warps=8)
    return dict(BLOCK_K=WIDE_BLOCK_K if sixteen else 16, num_warps=8, num_stages=1)

from .knn import knn_decode, knn_select_triton, knn_topk_packed, sm_count  # noqa: E402  (the fused path inlines the jit ones)


def _next_pow2(x: int) -> int:
    return 1 << max(0, (x - 1).bit_length())


# Floor of U_PAD: the encoding's padded width 2 U_PAD is at least 32 columns. The encoding is a
# dot operand converted in registers (fp32 -> the inputs' dtype), for which Triton 3.6 gives its
# sm_90 MMA operands kWidth = 8; such a 16-bit dot with K = 16 is miscompiled (session 26, H200:
# d_rpe = 16, i.e. 16 columns, gave rel err 0.67-1.0 in fp16 and bf16, forward and backward, and
# 32 columns 1.2e-3 on the same inputs (benchmarks/fwd16_diag.py); v2's bf16 BLOCK_K = 16 error was
# the same shape of dot). compile_report.py flags any such dot (test_compile_sm90.py). Channels
# past d_rpe get zero weights, so the padding changes no result.
RPE_U_PAD_MIN = 16
# 16-bit dots of the tensor-core kernels fed as fp32 ("ieee", exact products, on the FMA units), as
# under the interpreter for bf16; a diagnostic knob (benchmarks/fwd16_diag.py), off.
UPCAST_16BIT_DOTS = False


def rpe_pad(d_rpe: int, dots: bool = True) -> int:
    """U_PAD of a launch (forward and backward): half the encoding's padded width, at least
    RPE_U_PAD_MIN for the tensor-core kernels (``dots``) and 8 for the heads kernels, whose
    products over the encoding are reductions on the CUDA cores, not dots."""
    return max(RPE_U_PAD_MIN if dots else 8, _next_pow2(d_rpe // 2))


def dot_upcast(dtype: torch.dtype) -> bool:
    """DOT_UPCAST of a launch: fp32 operands for the interpreter's bf16 dots (its bf16 dot is
    wrong) and, with the UPCAST_16BIT_DOTS knob, for every 16-bit dot."""
    sixteen = dtype in (torch.bfloat16, torch.float16)
    return (interpreter_on() and dtype == torch.bfloat16) or (UPCAST_16BIT_DOTS and sixteen)


def rows_pad(G: int, H: int, dtype: torch.dtype) -> int:
    """GH_PAD, the padded number of (group, head) rows of the kernels' dots (>= 16 for tl.dot).

    Forward and backward must agree (the dropout offsets depend on it), so both call this. (A
    floor of 32 rows for 16-bit inputs, tried in v2b, was not the fix of the H100's bf16 error:
    BLOCK_K = 16 was; see prune_tile_configs.) ``dtype`` is kept for that kind of rule.
    """
    return max(16, _next_pow2(G * H))


# fp32 dots of the tensor-core kernels on the tensor cores (tf32 where torch allows it, else
# 3xTF32) instead of "ieee" dots on the FMA units. Off: on the H200 (session 24, triton 3.6) the
# BLOCK_K = 16 compilations with tf32 and 3xTF32 dots gave rel err 0.63 on every query row while
# "ieee" gave 3e-7. With it on, BLOCK_K = 16 is never compiled for them (prune_tile_configs,
# tensor_core_config); benchmarks/bench_ab.py times both ways until one is shown right and faster.
FP32_TENSOR_CORE_DOTS = False


def _dot_precision(dtype: torch.dtype) -> str:
    """input_precision of the tensor-core kernels' fp32 / fp64 dots: "ieee" (fp32 accuracy on the
    FMA units; v2 measured 2.5 ms for anchor-to-all that way) unless FP32_TENSOR_CORE_DOTS."""
    if dtype == torch.float32 and FP32_TENSOR_CORE_DOTS and not interpreter_on():
        return "tf32" if torch.backends.cuda.matmul.allow_tf32 else "tf32x3"
    if dtype in (torch.float32, torch.float64):
        return "ieee"
    return "tf32"  # 16-bit inputs: ignored by tl.dot


# Columns per "ieee" logits dot of the tensor-core kernels (chunked_row_dots); 0: whole-width dots
# (the fp32 G = 6 kernels before v14, which spill; kept for A/B runs). 16 since v35 (session 49,
# H200, fp32 G = 6 forward as a CUDA graph: anchor-to-all B = 3 1.120 -> 0.818 ms, many agents
# 2.512 -> 1.782 ms against 32 columns; many agents forward + backward 6.92 -> 5.60 ms).
FMA_DOT_CHUNK = 16
# v34 (option, off): the logits dots chunked the same way when fp32 dots run on the tensor cores
# (FP32_TENSOR_CORE_DOTS: 3xTF32). Whole-width 3xTF32 tiles do not fit the G = 6 kernels' shared
# memory (session 43: 264 / 458 KiB forward / backward); chunked they need 211 / 168 KiB on sm_90.
# Never fewer than 32 columns there: 16-deep tf32 chunks gave rel err 5e-2 on the H200 (session 49).
CHUNKED_TENSOR_CORE_DOTS = False
TENSOR_CORE_MIN_CHUNK = 32


def fma_dot_chunk(dtype: torch.dtype, precision: str, d_head: int) -> int:
    """DOT_CHUNK of a tensor-core kernel launch: FMA_DOT_CHUNK (at most d_head, a power of two
    dividing it) where the dots run on the FMA units (fp32 / fp64 "ieee"), or on the tensor cores
    from fp32 inputs with CHUNKED_TENSOR_CORE_DOTS (at least TENSOR_CORE_MIN_CHUNK); else 0."""
    on_tensor_cores = precision in ("tf32", "tf32x3")
    if (FMA_DOT_CHUNK <= 0 or dtype not in (torch.float32, torch.float64)
            or not (precision == "ieee" or (CHUNKED_TENSOR_CORE_DOTS and on_tensor_cores))):
        return 0
    least = TENSOR_CORE_MIN_CHUNK if on_tensor_cores else 16  # a dot's K is at least 16
    chunk = 1 << (min(max(FMA_DOT_CHUNK, least), d_head).bit_length() - 1)  # a power of two (tl.arange)
    while chunk > least and d_head % chunk:
        chunk //= 2
    return chunk if chunk >= least and d_head % chunk == 0 else 0


def dot_chunk_knobs() -> Tuple[int, bool]:
    """The knobs ``fma_dot_chunk`` reads, for the launch keys: a variant that did not fit or
    compile with one setting is tried again with another."""
    return FMA_DOT_CHUNK, CHUNKED_TENSOR_CORE_DOTS


# Tests set this: every kernel output buffer starts as NaN / -1 instead of uninitialised memory,
# so an element the kernel fails to write shows up.
POISON_OUTPUTS = False


def _out(shape, dtype, device):
    if not POISON_OUTPUTS:
        return torch.empty(shape, dtype=dtype, device=device)
    fill = float("nan") if dtype.is_floating_point else -1
    return torch.full(shape, fill, dtype=dtype, device=device)


# How a call without ``knn=`` selects its neighbours:
#   False: the selection kernel (knn.py, many queries per program) runs first, then the attention
#          kernel reads its [B, M, k] output: two launches.
#   True:  one launch; each attention program first selects for its own query (one row per
#          program). Measured slower on an H100 (docs/perf-notes.md, v1), hence not the default.
FUSE_SELECTION = False


# Splitting each query's neighbour list over several programs (flash-decoding) when B * M
# programs alone would leave the GPU idle (HPTR: 40 traffic lights, 64 agents' anchors):
#   None: split_count's heuristic; an int forces that many splits (tests; 1 disables).
# Off by default in eager calls: on the H100 they are bound by launch overhead at these sizes,
# and the merge adds launches (v2: enhance-TL 0.83 -> 1.21 ms with 3 splits); gpu_check times both.
SPLITS: Optional[int] = 1
# In a CUDA graph (hptr.graphs, the streaming step) the host cost of the merge is paid once, so
# SPLITS = 1 means the heuristic inside ``dispatch.graph_mode()``, which hptr.graphs enters for the
# warm-up and the capture alike. (Until session 32 the heuristic keyed on the stream capturing:
# the warm-up then ran whole lists and the capture compiled the split plan's kernels; the layer
# captures of bench_forward failed on an H100 for every split case but the G = 1 bf16 ones; cause
# not yet confirmed on a GPU: tests/test_hptr_graphs.py -k split_lists.) v10 (session 24): the
# graphed bf16 streaming step on the H200 spent 2.06 of its 2.89 ms of kernel time in 10 KNARPE
# launches of 64-query layers (64 programs on 132 SMs, each walking up to 360 neighbours alone).
SPLIT_IN_GRAPHS = True
# The heuristic splits lists until B * M * splits reaches this many programs per SM (G = 1: a
# guess, not yet timed on a GPU).
SPLIT_PROGRAMS_PER_SM = 4
# The same for G > 1, 3 since v39 (session 52, H100, group_probe.py, cores alone): at 512 agents
# (B * M = 512 rows on 132 SMs, ~3.9 waves of one 8-warp program per SM) the 2 splits of 4 per SM
# were slower than whole lists in every G = 6 kernel (forward bf16 372.4 against 339.8 us, fp32
# 1517.4 / 1472.9; backward bf16 682.3 / 638.1, fp32 compact 2943.0 / 2904.4), while at 64 agents
# its 6 splits gained 30-50 %. With 3, 512 rows take whole lists; anchor-to-all at 64 agents
# (B = 1 and 3) keeps its split count, 256 agents take 2 (were 3).
GROUP_SPLIT_PROGRAMS_PER_SM = 3
# split length: a multiple of every BLOCK_K a split launch may take (v37's 64 only where it divides, wide_chunks)
SPLIT_ALIGN = 32


def split_block_multiple(device: torch.device) -> int:
    """The largest BLOCK_K a split launch on ``device`` may run with, which SPLIT_ALIGN must be a
    multiple of: each program walks BLOCK_K-slot chunks from its split's start, masked only at the
    list's end, so a chunk longer than the split would also walk the next split's slots. 32 on
    CUDA (the tensor-core kernels' configs, and tensor_core_config's raise to 32 for 16-bit and
    tf32 dots; v37's 64-slot configs only where the split length is a multiple of 64,
    ``wide_chunks``), 16 on the interpreter (its fixed configs)."""
    return 32 if device.type == "cuda" else 16


def _sm_count(device: torch.device) -> int:
    return sm_count(device) if device.type == "cuda" else 1  # the interpreter: splits only when forced


def split_count(B: int, M: int, k: int, device: torch.device, G: int = 1) -> Tuple[int, int]:
    """(splits, slots per split) of the neighbour lists of G-row queries. Splits never exceed one
    aligned chunk each, and depend on B * M only through the number of programs (no autotune key
    changes). SPLITS = 1 (the default) splits by the heuristic inside ``graph_mode()``
    (SPLIT_IN_GRAPHS)."""
    forced = SPLITS
    if forced == 1 and SPLIT_IN_GRAPHS and device.type == "cuda" and graph_mode_on():
        forced = None
    return split_plan(B, M, k, device, forced, G)


def split_plan(B: int, M: int, k: int, device: torch.device, forced: Optional[int],
               G: int = 1) -> Tuple[int, int]:
    """(splits, slots per split) for ``forced`` splits, or None: about SPLIT_PROGRAMS_PER_SM
    (G > 1: GROUP_SPLIT_PROGRAMS_PER_SM) programs per SM over B * M queries; at most one split
    per aligned chunk. Shared by the forward's split_count and the backward's
    heads_backward_splits."""
    chunks = max(1, -(-k // SPLIT_ALIGN))
    if forced is not None:
        want = forced
    else:
        per_sm = GROUP_SPLIT_PROGRAMS_PER_SM if G > 1 else SPLIT_PROGRAMS_PER_SM
        want = -(-(per_sm * _sm_count(device)) // max(1, B * M))
    want = max(1, min(int(want), chunks))
    split_len = -(-chunks // want) * SPLIT_ALIGN
    splits = -(-k // split_len)
    if splits > 1 and SPLIT_ALIGN % split_block_multiple(device):
        raise RuntimeError(f"attention_fwd.SPLIT_ALIGN = {SPLIT_ALIGN} is not a multiple of "
                           f"{split_block_multiple(device)}, the largest BLOCK_K a split launch on {device.type} may "
                           "use: the splits would overlap")
    return splits, split_len


def merge_splits(z, sigma, lse, kept):
    """Combine per-split softmax states [S, ...] into one (log-sum-exp weighting): the torch
    reference of ``_merge_splits_kernel`` (tests compare the two).

    Each split's z, sigma, kept are normalised by its own sum; a split with no neighbour has
    lse = -inf and weight 0, a query with none at all keeps lse = -inf and zeros."""
    S, B, M, G, D = z.shape
    H = lse.shape[-1]
    lse_all = torch.logsumexp(lse, dim=0)
    w = torch.exp(lse - torch.where(torch.isinf(lse_all), torch.zeros_like(lse_all), lse_all))  # [S, B, M, G, H]
    z = (z.view(S, B, M, G, H, D // H) * w[..., None]).sum(0).view(B, M, G, D)
    sigma = (sigma * w[..., None]).sum(0)
    kept = (kept * w).sum(0)
    return z, sigma, lse_all, kept


@triton.jit
def merged_split_rows(z_ptr, sigma_ptr, lse_ptr, kept_ptr, r, r_ok, R, S, DH: tl.constexpr, D_RPE: tl.constexpr,
                      DH_PAD: tl.constexpr, RPE_PAD: tl.constexpr, S_PAD: tl.constexpr):
    """The log-sum-exp merge of rows r (mask r_ok) of S split states z [S, R, DH], sigma
    [S, R, d_rpe], lse and kept [S, R] (contiguous): (z, sigma, kept, lse) of the whole lists,
    accumulated in lse's dtype; rows with no neighbour in any split get lse = -inf and zeros.
    Shared by _merge_splits_kernel and _value_epilogue_kernel."""
    s = tl.arange(0, S_PAD)
    lse = tl.load(lse_ptr + s[:, None] * R + r[None, :], mask=(s < S)[:, None] & r_ok[None, :], other=-float("inf"))
    top = tl.max(lse, axis=0)
    top_safe = tl.where(top == -float("inf"), 0.0, top)
    total = tl.sum(tl.exp(lse - top_safe[None, :]), axis=0)
    lse_all = tl.where(top == -float("inf"), -float("inf"), top_safe + tl.log(tl.where(total > 0.0, total, 1.0)))
    shift = tl.where(lse_all == -float("inf"), 0.0, lse_all)
    e = tl.arange(0, DH_PAD)
    c = tl.arange(0, RPE_PAD)
    z_mask = r_ok[:, None] & (e < DH)[None, :]
    sig_mask = r_ok[:, None] & (c < D_RPE)[None, :]
    z_acc = tl.zeros((r.shape[0], DH_PAD), lse.dtype)
    sig_acc = tl.zeros((r.shape[0], RPE_PAD), lse.dtype)
    kept_acc = tl.zeros((r.shape[0],), lse.dtype)
    for split in range(S):
        w = tl.exp(tl.load(lse_ptr + split * R + r, mask=r_ok, other=-float("inf")) - shift)
        z_acc += w[:, None] * tl.load(z_ptr + (split * R + r[:, None]) * DH + e[None, :], mask=z_mask, other=0.0)
        sig_acc += w[:, None] * tl.load(sigma_ptr + (split * R + r[:, None]) * D_RPE + c[None, :], mask=sig_mask,
                                        other=0.0)
        kept_acc += w * tl.load(kept_ptr + split * R + r, mask=r_ok, other=0.0)
    return z_acc, sig_acc, kept_acc, lse_all


@triton.jit
def _merge_splits_kernel(z_ptr, sigma_ptr, lse_ptr, kept_ptr, z_out_ptr, sigma_out_ptr, lse_out_ptr, kept_out_ptr,
                         R, S, DH: tl.constexpr, D_RPE: tl.constexpr, DH_PAD: tl.constexpr, RPE_PAD: tl.constexpr,
                         S_PAD: tl.constexpr, BLOCK_R: tl.constexpr):
    """merge_splits for BLOCK_R (query, group, head) rows r: the S splits' states of a row are
    z [S, R, DH], sigma [S, R, d_rpe], lse and kept [S, R] (the split outputs, contiguous)."""
    r = tl.program_id(0).to(tl.int64) * BLOCK_R + tl.arange(0, BLOCK_R)
    r_ok = r < R
    z_acc, sig_acc, kept_acc, lse_all = merged_split_rows(z_ptr, sigma_ptr, lse_ptr, kept_ptr, r, r_ok, R, S, DH,
                                                          D_RPE, DH_PAD, RPE_PAD, S_PAD)
    e = tl.arange(0, DH_PAD)
    c = tl.arange(0, RPE_PAD)
    z_mask = r_ok[:, None] & (e < DH)[None, :]
    tl.store(z_out_ptr + r[:, None] * DH + e[None, :], z_acc, mask=z_mask)
    tl.store(sigma_out_ptr + r[:, None] * D_RPE + c[None, :], sig_acc, mask=r_ok[:, None] & (c < D_RPE)[None, :])
    tl.store(lse_out_ptr + r, lse_all, mask=r_ok)
    tl.store(kept_out_ptr + r, kept_acc, mask=r_ok)


def merge_splits_triton(z, sigma, lse, kept):
    """merge_splits in one launch. In a CUDA graph the torch version is ~13 small kernels per
    layer (logsumexp, exp, where, four products and sums); session 26's graphed streaming step
    spent ~0.1 ms in its 40 sums alone."""
    S, B, M, G, D = z.shape
    H, d_rpe = lse.shape[-1], sigma.shape[-1]
    R = B * M * G * H
    z_out = _out((B, M, G, D), z.dtype, z.device)
    sigma_out = _out((B, M, G, H, d_rpe), sigma.dtype, z.device)
    lse_out = _out((B, M, G, H), lse.dtype, z.device)
    kept_out = _out((B, M, G, H), kept.dtype, z.device)
    if R:
        block_r = 8
        _merge_splits_kernel[(triton.cdiv(R, block_r),)](
            z, sigma, lse, kept, z_out, sigma_out, lse_out, kept_out, R, S,
            DH=D // H, D_RPE=d_rpe, DH_PAD=_next_pow2(D // H), RPE_PAD=_next_pow2(d_rpe), S_PAD=_next_pow2(S),
            BLOCK_R=block_r, num_warps=4)
    return z_out, sigma_out, lse_out, kept_out


@triton.jit
def _value_epilogue_kernel(z_ptr, sigma_ptr, lse_ptr, kept_ptr, wv_ptr, z_all_ptr, lse_out_ptr, kept_out_ptr,
                           Q, S, Z_STRIDE, H: tl.constexpr, DH: tl.constexpr, D_RPE: tl.constexpr,
                           DH_PAD: tl.constexpr, RPE_PAD: tl.constexpr, S_PAD: tl.constexpr, BLOCK_Q: tl.constexpr,
                           UPCAST: tl.constexpr, KEPT_COLS: tl.constexpr, KEPT_PAD_P2: tl.constexpr):
    """z_all = z + W^v_h sigma for BLOCK_Q (query, group) rows q and one head h, merging the S
    split states on the way (S = 1: none), written in the weights' dtype.

    The split states are those of _merge_splits_kernel (row (q, h) of z [S, Q H, DH], sigma
    [S, Q H, d_rpe], lse and kept [S, Q H]); W^v_h^T [d_rpe, DH] comes from wv (the value rows
    of the internal-order encoding weight, [H, DH, d_rpe]). The merged sigma is rounded to that
    dtype for the tensor-core dot (fp32 accumulation), as a 16-bit GEMM of it would.

    Rows of z_all are Z_STRIDE apart. With KEPT_COLS > 0 each row also carries, after its H DH
    columns, kept (column H DH + h, rounded to the weights' dtype) and zeros up to KEPT_COLS
    columns (written by head 0's programs), so that one GEMM applies both the output projection
    and the bias columns (``project_out_kept_columns``)."""
    h = tl.program_id(1)
    q = tl.program_id(0).to(tl.int64) * BLOCK_Q + tl.arange(0, BLOCK_Q)
    q_ok = q < Q
    R = Q * H
    r = q * H + h
    z_acc, sig_acc, kept_acc, lse_all = merged_split_rows(z_ptr, sigma_ptr, lse_ptr, kept_ptr, r, q_ok, R, S, DH,
                                                          D_RPE, DH_PAD, RPE_PAD, S_PAD)
    e = tl.arange(0, DH_PAD)
    c = tl.arange(0, RPE_PAD)
    wv_t = tl.load(wv_ptr + (h * DH + e[None, :]) * D_RPE + c[:, None], mask=(c < D_RPE)[:, None] & (e < DH)[None, :],
                   other=0.0)  # [RPE_PAD, DH_PAD]
    z_all = z_acc + mma(sig_acc.to(wv_t.dtype), wv_t, "tf32", UPCAST)  # (input_precision: fp32 operands only)
    row = z_all_ptr + q * Z_STRIDE
    tl.store(row[:, None] + h * DH + e[None, :], z_all.to(z_all_ptr.dtype.element_ty),
             mask=q_ok[:, None] & (e < DH)[None, :])
    if KEPT_COLS > 0:
        # rounded to nearest even, as torch's cast of kept was (Triton 3.6's interpreter ignores the
        # mode and truncates; the test suite makes it round, tests/triton_interpreter_rounding.py)
        tl.store(row + H * DH + h, kept_acc.to(z_all_ptr.dtype.element_ty, fp_downcast_rounding="rtne"), mask=q_ok)
        if KEPT_COLS > H:
            p = tl.arange(0, KEPT_PAD_P2)
            tl.store(row[:, None] + H * DH + H + p[None, :], tl.zeros((BLOCK_Q, KEPT_PAD_P2), z_all_ptr.dtype.element_ty),
                     mask=q_ok[:, None] & (p < KEPT_COLS - H)[None, :] & (h == 0))
    tl.store(lse_out_ptr + r, lse_all, mask=q_ok)
    tl.store(kept_out_ptr + r, kept_acc, mask=q_ok)


# Inference in 16 bits (no autograd, no dropout): the kernel after the attention computes z + W^v_h
# sigma itself (and merges split lists on the way), in place of the merge, an fp32 batched GEMM and
# a cast to the compute dtype (three launches per layer; session 26's graphed step spent ~0.1 ms in
# those GEMMs alone). False: the separate launches (A/B runs).
FUSED_VALUE_EPILOGUE = True


def kept_columns(n_head: int, dtype: torch.dtype) -> int:
    """Columns after z_all's D that carry kept (n_head of them) and zeros: rows stay a multiple
    of 16 bytes, which cuBLAS's fast GEMM kernels want (H = 4 in bf16: 8 columns)."""
    per_16_bytes = max(1, 16 // dtype.itemsize)
    return -(-n_head // per_16_bytes) * per_16_bytes


def value_epilogue(z, sigma, lse, kept, wv, with_kept: bool = False):
    """(z_all [B, M, G, D] in wv's dtype, lse, kept [B, M, G, H] fp32): z + W^v_h sigma of the
    attention kernel's fp32 outputs (with a leading split dimension S, or without: S = 1), wv
    the [H, DH, d_rpe] value rows of the internal-order encoding weight, 16-bit.

    ``with_kept``: z_all is [B, M, G, D + kept_columns(H)] instead, kept (in wv's dtype) and zeros
    in the last columns, for :func:`project_out_kept_columns`."""
    if z.dim() == 4:
        z, sigma, lse, kept = z[None], sigma[None], lse[None], kept[None]
    z, sigma, lse, kept = z.contiguous(), sigma.contiguous(), lse.contiguous(), kept.contiguous()
    S, B, M, G, D = z.shape
    H, DH, d_rpe = wv.shape
    Q = B * M * G
    extra = kept_columns(H, wv.dtype) if with_kept else 0
    z_all = _out((B, M, G, D + extra), wv.dtype, z.device)
    lse_out = _out((B, M, G, H), lse.dtype, z.device)
    kept_out = _out((B, M, G, H), kept.dtype, z.device)
    if Q:
        block_q = 16  # the dot's M
        _value_epilogue_kernel[(triton.cdiv(Q, block_q), H)](
            z, sigma, lse, kept, wv, z_all, lse_out, kept_out, Q, S, D + extra,
            H=H, DH=DH, D_RPE=d_rpe, DH_PAD=max(16, _next_pow2(DH)), RPE_PAD=max(32, _next_pow2(d_rpe)),
            S_PAD=_next_pow2(S), BLOCK_Q=block_q, UPCAST=dot_upcast(wv.dtype), KEPT_COLS=extra,
            KEPT_PAD_P2=_next_pow2(max(1, extra - H)), num_warps=4)
    return z_all, lse_out, kept_out


def seed_tensor(seed, device) -> torch.Tensor:
    """The dropout seed as the kernels read it: a one-element int64 tensor on ``device``.

    A tensor is used as is (no copy, no sync); a Python int (tests, direct calls) is wrapped.
    """
    if isinstance(seed, torch.Tensor):
        if seed.device != torch.device(device):
            raise ValueError(f"the dropout seed is on {seed.device}, the inputs on {device}")
        return seed.reshape(-1)[:1].to(torch.int64)
    return torch.tensor([int(seed)], dtype=torch.int64, device=device)


def attention_core_forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, k, *, knn=None, kv_invalid=None,
                           dist_limit=None, q_invalid=None, dropout_p=0.0, seed=0, fuse_selection=None,
                           value_weight=None, with_kept=False, shared_kv=False):
    """Launch the fused kernel on projected inputs.

    q_scaled [B, M, G, D] (q projections times 1/sqrt(d_head)), qhat [B, M, G, H, d_rpe]
    (W^k_h^T q_scaled in the internal channel order), kv_proj [B, N, 2D] (k then v), all in the
    compute dtype; kv_proj contiguous, q_scaled and qhat contiguous or column ranges of one
    projection's rows (``query_row_strides``). Without ``knn`` the neighbours are selected first, by the
    selection kernel or (``fuse_selection``, default ``FUSE_SELECTION``) inside this kernel.
    Returns (fp32, or fp64 for fp64 inputs) z [B, M, G, D] (sum a v), sigma [B, M, G, H, d_rpe] (sum a rho, internal order),
    lse and kept [B, M, G, H] (log-sum-exp of the scaled logits, -inf for a query with no
    neighbour; sum of kept weights, 1 without dropout), and the selection (idx int64, masked bool)
    with q_invalid folded into masked. With ``value_weight`` (W^v as [H, DH, d_rpe], 16-bit, for
    inference) z comes back as z + W^v_h sigma in that dtype and sigma as None (``value_epilogue``;
    ``with_kept``: with kept in extra columns).
    ``shared_kv`` (v33, ``absorbed.py``): kv_proj is [B, N, D], one tensor as both k and v (the raw
    key tokens; fp32 under autocast is read as is and rounded in the kernel), H = 1, G >= 2, and no
    value epilogue.
    """
    B, M, G, D = q_scaled.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    N = kv_proj.shape[1]
    device = q_scaled.device
    fuse_selection = FUSE_SELECTION if fuse_selection is None else fuse_selection
    if knn is None and not fuse_selection and M > 0 and B > 0:
        knn = knn_select_triton(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit)
        kv_invalid = dist_limit = None  # now part of the selection
    if knn is not None:
        idx = knn[0].contiguous()
        masked = knn[1] if q_invalid is None else knn[1] | q_invalid[:, :, None]
        masked = masked.contiguous()
    else:
        idx = _out((B, M, k), torch.int64, device)
        masked = _out((B, M, k), torch.int8, device)  # written by the kernel as 0/1
    acc = torch.float64 if q_scaled.dtype == torch.float64 else torch.float32
    # the one-launch selection needs the whole list in one program
    splits, split_len = split_count(B, M, k, device, G) if knn is not None else (1, max(k, 1))
    lead = (splits,) if splits > 1 else ()
    z = _out(lead + (B, M, G, D), acc, device)
    # with the value epilogue and whole lists, sigma only feeds the epilogue's 16-bit dot, which
    # rounds it to value_weight's dtype first (its split merge is then a product by exactly 1):
    # stored in that dtype, the same result from half the bytes (the inference call's peak)
    sigma_dtype = value_weight.dtype if value_weight is not None and splits == 1 else acc
    sigma = _out(lead + (B, M, G, H, d_rpe), sigma_dtype, device)
    lse = _out(lead + (B, M, G, H), acc, device)
    kept = _out(lead + (B, M, G, H), acc, device)
    if M > 0 and B > 0:
        geo = torch.float64 if q_pose.dtype == torch.float64 else torch.float32
        f_xy = frequency_table(d_rpe, geo, device)
        limit_mode, limit_value, limit_ptr = 0, 0.0, f_xy
        if knn is None and isinstance(dist_limit, torch.Tensor):
            limit_mode, limit_ptr = 2, dist_limit.to(torch.float32).contiguous()
        elif knn is None and dist_limit is not None:
            limit_mode, limit_value = 1, float(dist_limit)
        has_invalid = knn is None and kv_invalid is not None
        kvi = kv_invalid.contiguous().view(torch.int8) if has_invalid else f_xy
        KP = max(2, _next_pow2(k))  # KP = 1 spills on sm_90 (knn.py)
        cdtype = q_scaled.dtype
        q_scaled, qhat, q_row, qhat_row = query_row_strides(q_scaled, qhat)
        kv_proj, kv_row = key_row_stride(kv_proj)
        q_pose_g, kv_pose_g = q_pose.detach().to(geo).contiguous(), kv_pose.detach().to(geo).contiguous()
        seed_t = seed_tensor(seed, device)
        acc_tl = tl.float64 if acc == torch.float64 else tl.float32
        U_PAD, GH_PAD = rpe_pad(d_rpe), rows_pad(G, H, cdtype)
        ran_heads = False
        if knn is not None and G == 1 and _is_pow2(H) and _is_pow2(D // H) and not shared_kv:
            many = many_programs(M * B * splits, device)
            kernel, config = pick_kernel(_knarpe_fwd_heads_tuned, _knarpe_fwd_heads_jit, INTERPRETER_HEADS_CONFIG,
                                         fixed_heads_config(many))

            def launch():
                kernel[(M, B, splits)](
                    q_scaled, qhat, kv_proj, q_pose_g, kv_pose_g, idx, masked.view(torch.int8), f_xy,
                    z, sigma, lse, kept, M, N, k, float(dropout_p), seed_t, split_len, q_row, qhat_row,
                    KV_ROW=kv_row, H=H, DH=D // H, D_RPE=d_rpe, U_PAD=rpe_pad(d_rpe, dots=False), GH_PAD=GH_PAD,
                    DROPOUT=dropout_p > 0.0, ACC=acc_tl, MANY_PROGRAMS=many, **config)

            ran_heads = launch_heads_kernel("forward", (H, D // H, d_rpe, cdtype), launch)
        if not ran_heads:
            wide = wide_chunks(G, shared_kv, geo, splits, split_len)
            kernel, config = pick_kernel(_knarpe_fwd_tuned, _knarpe_fwd_jit, INTERPRETER_CONFIG,
                                         fixed_fwd_config(cdtype, wide))

            def launch_variant(compact, precision):
                kernel[(M, B, splits)](
                    q_scaled, qhat, kv_proj, q_pose_g, kv_pose_g, idx, masked.view(torch.int8), kvi, limit_ptr,
                    f_xy, z, sigma, lse, kept, M, N, k, limit_value, float(dropout_p), seed_t, split_len,
                    q_row, qhat_row, KV_ROW=kv_row, V_COL=0 if shared_kv else D, G=G, H=H, DH=D // H,
                    D_PAD=_next_pow2(D), D_RPE=d_rpe, U_PAD=U_PAD,
                    GH_PAD=GH_PAD, G_PAD=max(16, _next_pow2(G)), KP=KP,
                    BLOCK_N=max(KP, 16), FUSED_KNN=knn is None, HAS_INVALID=has_invalid, LIMIT_MODE=limit_mode,
                    DROPOUT=dropout_p > 0.0, DOT_PRECISION=precision,
                    DOT_UPCAST=dot_upcast(cdtype), ACC=acc_tl,
                    EXACT_D2=not interpreter_on(), COMPACT=compact,
                    DOT_CHUNK=fma_dot_chunk(cdtype, precision, D // H), WIDE_CHUNKS=wide,
                    **tensor_core_config(config, cdtype, precision, geo),
                )

            launch_key = (G, H, D // H, d_rpe, KP, cdtype, knn is None, has_invalid, limit_mode, dropout_p > 0.0,
                          autotune_on(), device, wide) + ((kv_proj.dtype,) if shared_kv else ()) + dot_chunk_knobs()
            try:
                launch_tensor_core("forward", launch_key, forward_variants(G, D, H, cdtype), launch_variant)
            except NoTensorCoreVariantFits as exc:
                warn_torch_core("forward", launch_key, exc)
                if knn is None:
                    idx, masked = knn_select_triton(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit)
                    if q_invalid is not None:
                        masked = masked | q_invalid[:, :, None]
                kv_both = torch.cat([kv_proj, kv_proj], -1).to(cdtype) if shared_kv else kv_proj
                out = torch_core_forward(q_scaled, qhat, kv_both, q_pose, kv_pose, idx, masked.view(torch.bool),
                                         dropout_p, seed_t)
                if value_weight is not None:
                    z_all, lse_out, kept_out = value_epilogue(*out[:4], value_weight, with_kept)
                    out = (z_all, None, lse_out, kept_out) + out[4:]
                return out
    if value_weight is not None:
        z, lse, kept = value_epilogue(z, sigma, lse, kept, value_weight, with_kept)
        sigma = None
    elif splits > 1:
        z, sigma, lse, kept = merge_splits_triton(z, sigma, lse, kept)
    masked = masked.view(torch.bool)
    if knn is None and q_invalid is not None:
        masked = masked | q_invalid[:, :, None]
    return z, sigma, lse, kept, idx, masked


def rows_apart(t, n_lead):
    """(t, row): ``t`` as rows over its first ``n_lead`` dims, ``row`` elements apart, each row's
    own elements contiguous: besides contiguous tensors, column ranges of one GEMM's output (the
    16-bit inference projection writes [q | q-hat (| k v)] rows in one launch). Any other layout
    is copied (row = the row's size)."""
    inner = math.prod(t.shape[n_lead:])
    if t.numel() == 0:
        return t.contiguous(), inner
    # the stride of the innermost leading dim not of size 1 (a size-1 dim's stride says nothing),
    # and every other such dim a whole number of those rows apart
    long_dims = [i for i in range(n_lead) if t.shape[i] > 1]
    row = t.stride(long_dims[-1]) if long_dims else inner
    uniform = all(t.stride(i) == row * math.prod(t.shape[i + 1:n_lead]) for i in long_dims)
    if not (uniform and t[(0,) * n_lead].is_contiguous() and row >= inner):
        return t.contiguous(), inner
    return t, row


def query_row_strides(q_scaled, qhat):
    """(q_scaled, qhat, q_row, qhat_row): q [B, M, G, D] and q-hat [B, M, G, H, d_rpe] as
    (query, group) rows (``rows_apart``)."""
    q_scaled, q_row = rows_apart(q_scaled, 3)
    qhat, qhat_row = rows_apart(qhat, 3)
    return q_scaled, qhat, q_row, qhat_row


def key_row_stride(kv_proj):
    """(kv_proj, kv_row): kv_proj [B, N, 2D] as key rows (``rows_apart``; 2 D when contiguous,
    more for the column range a self-attention call shares with its queries)."""
    return rows_apart(kv_proj, 2)


def torch_core_forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, dropout_p, seed_t):
    """The core with the torch reference, for a launch no kernel variant fits: the same outputs
    as ``attention_core_forward`` given the selection, the kernels' dropout mask included."""
    B, M, G, D = q_scaled.shape
    keep = None
    if dropout_p > 0.0:
        keep = dropout_keep_mask(seed_t, B, M, G, qhat.shape[3], idx.shape[2], dropout_p, q_scaled.dtype,
                                 q_scaled.device)
    z, sigma, lse, kept = reference.attention_core(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked,
                                                   dropout_p=dropout_p, keep=keep)
    return z, sigma, lse, kept, idx, masked


# the frequency table, made once per (d_rpe, dtype, device); weight-derived tensors: derived.py
_FREQ_CACHE = {}


def frequency_table(d_rpe: int, dtype: torch.dtype, device) -> torch.Tensor:
    """The d_rpe/8 PE(x)/PE(y) frequencies the kernels read, made once per (d_rpe, dtype, device)."""
    device = torch.device(device)
    key = (d_rpe, dtype, device)
    hit = _FREQ_CACHE.get(key)
    if hit is not None:
        return hit
    table = xy_frequencies(d_rpe, dtype, device)
    if may_keep_tensors(device):
        _FREQ_CACHE[key] = table
    return table


def derived_rows(weight, tag, sections, finish, rowwise=None):
    """``finish(i, rowwise(weight).split(sections)[i])`` for each row block i, a derived tensor
    (cached on the weight in eager inference; ``rowwise``: a function acting on each row alone,
    default none). While autograd tracks the weight, one split feeds them all: its backward is one
    cat, where a slice per block would cost a zero fill and a copy each, and their sum another
    launch (session 29: ~20 of a KNARPE call's ~60 backward ops were those)."""
    rowwise = rowwise or (lambda t: t)
    if tracked(weight):
        return tuple(finish(i, rows) for i, rows in enumerate(rowwise(weight).split(sections)))
    starts = [0]
    for size in sections[:-1]:
        starts.append(starts[-1] + size)
    return tuple(derived(weight, (tag, i),
                         lambda i=i, start=start, size=size: finish(i, rowwise(weight.narrow(0, start, size))))
                 for i, (start, size) in enumerate(zip(starts, sections)))


# 16-bit inference projects [q_scaled | qhat] (self-attention: [q_scaled | qhat | k v]) with one GEMM
# and the kernels read the column ranges in place (v18). False: a GEMM each, contiguous (A/B runs).
ONE_GEMM_PROJECTION = True


def project_inputs(q, kv, in_proj_weight, in_proj_bias, rpe_weight, n_head, kv_is_q=False):
    """The per-token GEMMs before the kernel: (q_scaled, qhat, kv_proj, (w_rpe_k, w_rpe_v)), the
    last the relative-pose weight's key and value rows in the internal channel order.
    ``kv_is_q``: the keys are the queries themselves (self-attention, G = 1, ``kv`` the same
    tokens): in 16-bit inference one GEMM then writes [q_scaled | qhat | k v] rows."""
    B, M, G, D = q.shape
    H = n_head
    DH = D // H
    d_rpe = rpe_weight.shape[1]
    device = q.device
    cdtype = compute_dtype(q)
    scale = 1.0 / math.sqrt(DH)

    def q_scaled_then_kv(i, rows):  # 1/sqrt(d_head) folded into the q rows: one launch less per call
        return ((rows * scale) if i == 0 else rows).to(cdtype)

    with torch.autocast(device.type, enabled=False):
        inference = not tracked(q, in_proj_weight, in_proj_bias, rpe_weight)
        # inference in 16 bits: qhat straight from q with the folded weight W^k_h^T W^q_h / sqrt(d_head)
        # (its 4x FLOPs cost nothing on tensor cores; in fp32 they would, for large batches); outside
        # a trace in the same GEMM as q: one launch writes [q_scaled | qhat] rows, which the kernels
        # read in place (a trace keeps two GEMMs and contiguous operands for the registered ops)
        fold_qhat = cdtype in (torch.bfloat16, torch.float16) and inference
        one_gemm = fold_qhat and ONE_GEMM_PROJECTION and not torch.compiler.is_compiling()
        q_c = q.to(cdtype)
        w_q, w_kv = derived_rows(in_proj_weight, ("q_scaled, kv", cdtype), [D, 2 * D], q_scaled_then_kv)
        b_q = b_kv = None
        if in_proj_bias is not None:
            b_q, b_kv = derived_rows(in_proj_bias, ("q_scaled, kv", cdtype), [D, 2 * D], q_scaled_then_kv)
        with_kv = one_gemm and kv_is_q and G == 1 and kv.shape[:2] == q.shape[:2]
        if one_gemm:
            def stacked(make_hat, source):  # rows [q_scaled | qhat (| k v)], as q_scaled_then_kv rounds them
                def make():
                    parts = [q_scaled_then_kv(0, source.narrow(0, 0, D)),
                             make_hat(source, rpe_weight, H, scale).to(cdtype)]
                    if with_kv:
                        parts.append(q_scaled_then_kv(1, source.narrow(0, D, 2 * D)))
                    return torch.cat(parts)
                return make

            tag = ("q_scaled, qhat, kv" if with_kv else "q_scaled, qhat", cdtype)
            w_qq = derived(in_proj_weight, tag, stacked(_qhat_weight, in_proj_weight), also=(rpe_weight,))
            b_qq = None
            if in_proj_bias is not None:
                b_qq = derived(in_proj_bias, tag, stacked(_qhat_bias, in_proj_bias), also=(rpe_weight,))
            q_rows = F.linear(q_c, w_qq, b_qq)  # [B, M, G, D + H d_rpe (+ 2 D)]
            q_scaled = q_rows[..., :D]
            qhat = q_rows[..., D:D + H * d_rpe].unflatten(-1, (H, d_rpe))
        else:
            q_scaled = F.linear(q_c, w_q, b_q).contiguous()  # [B, M, G, D]
        if with_kv:
            kv_proj = q_rows[:, :, 0, D + H * d_rpe:]  # [B, N = M, 2D], rows of the same GEMM
        else:
            kv_proj = F.linear(kv.to(cdtype), w_kv, b_kv).contiguous()  # [B, N, 2D]
        # internal channel order (views and one cat, no index tensor), by rows (it reorders columns)
        w_rpe_k, w_rpe_v = derived_rows(rpe_weight, ("internal", cdtype), [D, D], lambda i, rows: rows,
                                        rowwise=lambda w: to_internal_rpe_order(w).to(cdtype))
        if fold_qhat and not one_gemm:
            w_hat = derived(in_proj_weight, ("qhat", cdtype), lambda: _qhat_weight(in_proj_weight, rpe_weight, H, scale)
                            .to(cdtype), also=(rpe_weight,))
            b_hat = None
            if in_proj_bias is not None:
                b_hat = derived(in_proj_bias, ("qhat", cdtype), lambda: _qhat_bias(in_proj_bias, rpe_weight, H, scale)
                                .to(cdtype), also=(rpe_weight,))
            qhat = F.linear(q_c, w_hat, b_hat).view(B, M, G, H, d_rpe)
        elif not fold_qhat:
            # qhat_gh = W^k_h^T q_gh: [H, B*M*G, DH] @ [H, DH, d_rpe]
            q_heads, w_k = q_scaled.view(-1, H, DH).transpose(0, 1), w_rpe_k.view(H, DH, d_rpe)
            if not inference or torch.compiler.is_compiling():
                qhat = torch.bmm(q_heads, w_k).transpose(0, 1).reshape(B, M, G, H, d_rpe).contiguous()
            else:
                # the batched GEMM writes the kernels' [B*M*G, H, d_rpe] layout through strides: no copy
                qhat = torch.empty(B * M * G, H, d_rpe, dtype=q_scaled.dtype, device=device)
                torch.bmm(q_heads, w_k, out=qhat.transpose(0, 1))
                qhat = qhat.view(B, M, G, H, d_rpe)
    return q_scaled, qhat, kv_proj, (w_rpe_k, w_rpe_v)


def _rpe_key_weight(rpe_weight, n_head, acc):
    """[H, d_head, d_rpe]: W^k_h in the internal channel order, in the accumulation dtype."""
    D = rpe_weight.shape[0] // 2
    return to_internal_rpe_order(rpe_weight[:D].to(acc)).view(n_head, D // n_head, rpe_weight.shape[1])


def _qhat_weight(in_proj_weight, rpe_weight, n_head, scale):
    """[H * d_rpe, D]: rows (h, c) of W^k_h^T W^q_h / sqrt(d_head), so that qhat = x W^T + b."""
    D = in_proj_weight.shape[1]
    acc = torch.float64 if in_proj_weight.dtype == torch.float64 else torch.float32
    w_q = (in_proj_weight[:D].to(acc) * scale).view(n_head, D // n_head, D)  # [H, DH, D]
    return torch.bmm(_rpe_key_weight(rpe_weight, n_head, acc).transpose(1, 2), w_q).reshape(-1, D)


def _qhat_bias(in_proj_bias, rpe_weight, n_head, scale):
    """[H * d_rpe]: W^k_h^T b^q_h / sqrt(d_head)."""
    D = in_proj_bias.shape[0] // 3
    acc = torch.float64 if in_proj_bias.dtype == torch.float64 else torch.float32
    b_q = (in_proj_bias[:D].to(acc) * scale).view(n_head, 1, D // n_head)  # [H, 1, DH]
    return torch.bmm(b_q, _rpe_key_weight(rpe_weight, n_head, acc)).reshape(-1)


def value_weight_acc(w_rpe_v, acc: torch.dtype, n_head: int) -> torch.Tensor:
    """W^v_h as [H, d_head, d_rpe] in the accumulation dtype of z and sigma (fp32 whatever the
    compute dtype, fp64 for fp64): the value product's weight."""
    D, d_rpe = w_rpe_v.shape
    if w_rpe_v.dtype != acc:
        w_rpe_v = derived(w_rpe_v, ("v", acc), lambda: w_rpe_v.to(acc))
    return w_rpe_v.view(n_head, D // n_head, d_rpe)


def value_product(z, sigma, wv, in_place: bool = False) -> torch.Tensor:
    """z + W^v_h sigma_h per head in one batched GEMM over heads: [rows, H, d_head], a strided
    view (z [..., D], sigma [..., H, d_rpe], wv [H, d_head, d_rpe]). ``in_place``: into z's
    buffer, the GEMM writing z's layout through strides."""
    H, DH, d_rpe = wv.shape
    z_heads = z.view(-1, H, DH).transpose(0, 1)  # [H, rows, DH]
    sigma_heads = sigma.view(-1, H, d_rpe).transpose(0, 1)
    if in_place:
        return z_heads.baddbmm_(sigma_heads, wv.transpose(1, 2)).transpose(0, 1)
    return torch.baddbmm(z_heads, sigma_heads, wv.transpose(1, 2)).transpose(0, 1)


def finish_output(z, sigma, kept, lse, w_rpe_v, rpe_bias, out_proj_weight, out_proj_bias, q_invalid, n_head,
                  dropout_p: float = 0.0):
    """z + W^v_h sigma + b^v * kept -> out projection -> exact zeros for queries with no neighbour.
    ``sigma`` None: z is z + W^v_h sigma already (``attention_bwd.KnarpeCoreValue``).

    Without dropout and without autograd, ``kept`` is 1 (to rounding) for a query with a
    neighbour and exactly 0 for one without, so both biases ride on it in one small GEMM,
    ``out = z_all W_out^T + kept [W_out,h b^v_h + b_out / H]_h^T``, and a query with no neighbour
    (z = sigma = kept = 0) gets exactly 0 with no mask; ``W^v_h sigma`` is added into z in place:
    3 launches instead of 6 (5 instead of 7 in bf16).
    """
    B, M, G, D = z.shape
    H = n_head
    DH = D // H
    cdtype = w_rpe_v.dtype
    weights = (rpe_bias, out_proj_weight, out_proj_bias)
    exact_kept = dropout_p == 0.0 and not tracked(z, sigma, kept, *weights)
    with torch.autocast(z.device.type, enabled=False):
        w_out = derived(out_proj_weight, ("cast", cdtype), lambda: out_proj_weight.to(cdtype))
        if sigma is None:  # z holds z + W^v_h sigma already (KnarpeCoreValue)
            z_all = z.view(-1, H, DH)
        else:
            # in place where z is this call's own untracked buffer: z_all is then contiguous and fp32
            # needs no transposing copy below, 16-bit one cast. (Inductor cannot lower the strided
            # in-place GEMM; it fuses the copy instead.)
            z_all = value_product(z, sigma, value_weight_acc(w_rpe_v, sigma.dtype, H),
                                  in_place=exact_kept and not torch.compiler.is_compiling())
        if exact_kept:
            # the transposition (if any) and the cast in one copy
            return project_out(_contiguous_as(z_all, cdtype).view(B, M, G, D), kept, rpe_bias, out_proj_weight,
                               out_proj_bias, H)
        if rpe_bias is not None:
            z_all = torch.addcmul(z_all, rpe_bias[D:].to(z.dtype).view(H, DH), kept.view(-1, H, 1))
        b_out = None
        if out_proj_bias is not None:
            b_out = derived(out_proj_bias, ("cast", cdtype), lambda: out_proj_bias.to(cdtype))
        out = F.linear(_contiguous_as(z_all, cdtype).view(B, M, G, D), w_out, b_out)
    return out.masked_fill(no_neighbour_queries(lse, q_invalid)[:, :, None, None], 0.0)


def no_neighbour_queries(lse, q_invalid):
    """bool [B, M]: the queries whose output is exactly 0, those with no unmasked neighbour
    (lse = -inf) and the padding ones (``q_invalid``)."""
    empty = torch.isinf(lse[:, :, 0, 0])
    return empty if q_invalid is None else empty | q_invalid


def project_out(z_all, kept, rpe_bias, out_proj_weight, out_proj_bias, n_head):
    """The exact-kept tail of ``finish_output``: ``z_all W_out^T + kept [W_out,h b^v_h + b_out /
    H]_h^T`` for z_all [B, M, G, D] in the compute dtype (z + W^v_h sigma)."""
    B, M, G, D = z_all.shape
    cdtype = z_all.dtype
    with torch.autocast(z_all.device.type, enabled=False):
        w_out = derived(out_proj_weight, ("cast", cdtype), lambda: out_proj_weight.to(cdtype))
        z_flat = z_all.reshape(-1, D)
        if rpe_bias is None and out_proj_bias is None:
            out = F.linear(z_flat, w_out)
        else:
            w_kept = derived(out_proj_weight, ("kept-bias", cdtype),
                             lambda: _kept_bias_weight(rpe_bias, out_proj_weight, out_proj_bias, n_head, cdtype),
                             also=(rpe_bias, out_proj_bias))
            out = torch.addmm(F.linear(kept.view(-1, n_head).to(cdtype), w_kept), z_flat, w_out.t())
    return out.view(B, M, G, D)


def _contiguous_as(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A contiguous copy in ``dtype``, cast and transposition in one launch. (``.to`` with
    contiguous_format returns a same-dtype 3-D tensor as is, however it is strided.)"""
    return t.contiguous() if t.dtype == dtype else t.to(dtype, memory_format=torch.contiguous_format)


def project_out_kept_columns(z_ext, rpe_bias, out_proj_weight, out_proj_bias, n_head):
    """``project_out`` as one GEMM: z_ext [B, M, G, D + C] holds z + W^v_h sigma, then kept and
    zeros (``value_epilogue(..., with_kept=True)``), multiplied by [W_out | kept-bias columns | 0].
    Saves a cast of kept and a K = H GEMM per call (session 32's eager profile: 10 such GEMMs a
    streaming step on a misaligned cuBLAS kernel, 29 us on an H100)."""
    B, M, G, C = z_ext.shape
    D = out_proj_weight.shape[0]
    cdtype = z_ext.dtype
    with torch.autocast(z_ext.device.type, enabled=False):
        w_ext = derived(out_proj_weight, ("kept-columns", cdtype, C),
                        lambda: _kept_columns_weight(rpe_bias, out_proj_weight, out_proj_bias, n_head, cdtype, C),
                        also=(rpe_bias, out_proj_bias))
        out = F.linear(z_ext.view(-1, C), w_ext)
    return out.view(B, M, G, D)


def _kept_columns_weight(rpe_bias, out_proj_weight, out_proj_bias, n_head, dtype, columns):
    """[D, columns]: W_out, the kept-bias columns of ``_kept_bias_weight``, then zeros."""
    D = out_proj_weight.shape[0]
    w = torch.zeros(D, columns, dtype=dtype, device=out_proj_weight.device)
    w[:, :D] = out_proj_weight.to(dtype)
    w[:, D:D + n_head] = _kept_bias_weight(rpe_bias, out_proj_weight, out_proj_bias, n_head, dtype)
    return w


def _kept_bias_weight(rpe_bias, out_proj_weight, out_proj_bias, n_head, dtype):
    """[D, H]: column h is W_out[:, head h] b^v_h + b_out / H (either bias may be None)."""
    D = out_proj_weight.shape[0]
    acc = torch.float64 if out_proj_weight.dtype == torch.float64 else torch.float32
    w = torch.zeros(D, n_head, dtype=acc, device=out_proj_weight.device)
    if rpe_bias is not None:
        b_v = rpe_bias[D:].to(acc).view(1, n_head, D // n_head)
        w += (out_proj_weight.to(acc).view(D, n_head, D // n_head) * b_v).sum(-1)
    if out_proj_bias is not None:
        w += out_proj_bias.to(acc)[:, None] / n_head
    return w.to(dtype)


def _eager_plain(*tensors) -> bool:
    """True for plain tensors outside torch.compile / torch.export tracing (their subclasses, e.g.
    FakeTensor or functorch's wrappers, are not plain) on a device that runs the kernels: the
    implementations can be called directly, without the registered ops' dispatch (tens of
    microseconds per op on the host, the eager bottleneck)."""
    if torch.compiler.is_compiling():
        return False
    return all(type(t) is torch.Tensor for t in tensors) and ops.kernels_run_on(tensors[0])


# Eager training calls run the whole layer as one autograd node (attention_layer.KnarpeLayer, v25:
# on the CPU -19 to -27 % host time a call against the ~45 nodes autograd otherwise records; the H100
# machine's per-node cost is higher, session 40); False, or KNARPE_LAYER_NODE=0 in the environment
# (a process and its children: benchmarks/gpu_ab.sh's NEW_ENV), runs the projections and the
# output GEMM through autograd around the KnarpeCoreValue node (v24).
LAYER_NODE = os.environ.get("KNARPE_LAYER_NODE", "1") != "0"


def _layer_node_fits(q4, kv, weights) -> bool:
    """Whether this call is eager training on plain tensors (parameters included) on a device that
    runs the kernels: KnarpeLayer's case."""
    return (_eager_plain(q4, kv) and all(w is None or type(w) in (torch.Tensor, torch.nn.Parameter) for w in weights)
            and tracked(q4, kv, *weights))


def _call_selection(select, q_pose, kv_pose, k, knn, kv_invalid, dist_limit, q_invalid):
    """(idx, masked) of a call: ``select``'s (which masks the q_invalid rows itself), or the given
    ``knn`` with the q_invalid rows masked."""
    if knn is None:
        return select(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit, q_invalid=q_invalid)
    return knn[0], (knn[1] if q_invalid is None else knn[1] | q_invalid[:, :, None])


def knarpe_attention_triton(q, kv, q_pose, kv_pose, k, in_proj_weight, in_proj_bias, out_proj_weight,
                            out_proj_bias, rpe_weight, rpe_bias, *, n_head, kv_invalid=None, q_invalid=None,
                            dist_limit=None, knn=None, dropout_p=0.0, deterministic: Optional[bool] = None,
                            cast_to: Optional[torch.dtype] = None):
    """Fused KNARPE attention; returns (out, (idx, masked)). Arguments are validated upstream;
    the rows of padded tokens are zeroed here (``reference.zero_padding``, after a cast to
    ``cast_to`` if given), and the zeroed copies are released after the input projections.

    The selection and the core run as the registered ops ``knarpe::knn_select`` and
    ``knarpe::attention_core`` (knarpe_kernels/ops.py), everything around them is plain torch, so
    the call traces under torch.compile / torch.export without a graph break. Differentiable
    (w.r.t. q, kv and the weights) through ``knarpe::attention_core_backward``; ``deterministic``
    picks its bitwise-reproducible scatter (None: follow
    ``torch.are_deterministic_algorithms_enabled()`` at backward time). With ``FUSE_SELECTION``
    (and no ``knn``) the one-launch path of ``attention_bwd.KnarpeCore`` runs instead (eager only).
    """
    squeeze = q.dim() == 3
    weights = (in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias, rpe_weight, rpe_bias)
    if absorbed.ABSORBED_KEYS and absorbed.why_not_absorbed(q, kv, knn, kv_invalid, n_head, weights,
                                                            FUSE_SELECTION) is None:
        # few queries over many keys: no key projection at all (v33, absorbed.py)
        out, selection = absorbed.absorbed_attention(
            q[:, :, None] if squeeze else q, kv, q_pose, kv_pose, k, *weights,
            n_head=n_head, kv_invalid=kv_invalid, q_invalid=q_invalid, dist_limit=dist_limit, knn=knn,
            dropout_p=dropout_p, cast_to=cast_to, deterministic=deterministic)
        return (out.squeeze(2) if squeeze else out), selection
    q, kv = reference.zero_padding(q, kv, q_invalid, kv_invalid, cast_to)
    q4 = q[:, :, None] if squeeze else q
    if LAYER_NODE and not (knn is None and FUSE_SELECTION) and _layer_node_fits(q4, kv, weights):
        # eager training: the whole layer as one autograd node (attention_layer.KnarpeLayer)
        from .attention_layer import knarpe_layer

        idx, masked = _call_selection(knn_select_triton, q_pose, kv_pose, k, knn, kv_invalid, dist_limit, q_invalid)
        out = knarpe_layer(q4, kv, q_pose, kv_pose, idx, masked, q_invalid, *weights, n_head, compute_dtype(q),
                           dropout_p, ops.dropout_seed(dropout_p, q.device), deterministic)
        return (out.squeeze(2) if squeeze else out), (idx, masked)
    q_scaled, qhat, kv_proj, (_, w_rpe_v) = project_inputs(q4, kv, in_proj_weight, in_proj_bias, rpe_weight, n_head,
                                                           kv_is_q=kv is q)
    seed = ops.dropout_seed(dropout_p, q.device)
    del q, q4, kv  # (the zeroed copies, where there are: not needed past the projections)
    value_weight = None  # the fused value epilogue's W^v, where it runs
    with_kept = False  # ... and kept rides in z's extra columns into the output GEMM
    if knn is None and FUSE_SELECTION:
        from .attention_bwd import knarpe_core

        z, sigma, lse, kept, idx, masked = knarpe_core(
            q_scaled, qhat, kv_proj, q_pose, kv_pose, k, knn=None, kv_invalid=kv_invalid, dist_limit=dist_limit,
            q_invalid=q_invalid, dropout_p=dropout_p, seed=seed, deterministic=deterministic)
    else:
        # with nothing tracing, the implementations directly, without the registered ops' dispatch
        # (tens of microseconds per op on the host, the eager bottleneck); with autograd, through
        # attention_bwd.KnarpeCore (the same forward and backward; session 29 on the CPU: an eager
        # training call's host time 3.2 -> ~2 ms)
        plain = _eager_plain(q_scaled, qhat, kv_proj)
        eager = plain and not tracked(q_scaled, qhat, kv_proj)
        idx, masked = _call_selection(knn_select_triton if plain else ops.knn_select_op, q_pose, kv_pose, k, knn,
                                      kv_invalid, dist_limit, q_invalid)
        if eager:
            if (FUSED_VALUE_EPILOGUE and dropout_p == 0.0 and w_rpe_v.dtype in (torch.bfloat16, torch.float16)
                    and not tracked(rpe_bias, out_proj_weight, out_proj_bias)):
                D, d_rpe = q_scaled.shape[-1], qhat.shape[-1]
                value_weight = w_rpe_v.view(n_head, D // n_head, d_rpe)
            with_kept = value_weight is not None and (rpe_bias is not None or out_proj_bias is not None)
            z, sigma, lse, kept, _, _ = attention_core_forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx.shape[2],
                                                               knn=(idx, masked), dropout_p=dropout_p, seed=seed,
                                                               value_weight=value_weight, with_kept=with_kept)
        elif plain:
            from .attention_bwd import KnarpeCoreValue

            # the core and the value product as one node: its backward needs no sigma (see there)
            wv = value_weight_acc(w_rpe_v, ops.acc_dtype(q_scaled.dtype), n_head)
            z, lse, kept = KnarpeCoreValue.apply(q_scaled, qhat, kv_proj, q_pose.detach(), kv_pose.detach(), idx,
                                                 masked, wv, dropout_p, seed, deterministic)
            sigma = None  # z is z + W^v_h sigma
        else:
            z, sigma, lse, kept = torch.ops.knarpe.attention_core(
                q_scaled, qhat, kv_proj, q_pose.detach(), kv_pose.detach(), idx, masked, float(dropout_p), seed,
                deterministic)
    del q_scaled, qhat, kv_proj  # (eager inference: freed before the output GEMMs, the call's peak)
    if with_kept:  # z is z + W^v_h sigma, then kept columns (value_epilogue)
        out = project_out_kept_columns(z, rpe_bias, out_proj_weight, out_proj_bias, n_head)
    elif value_weight is not None:  # z is z + W^v_h sigma already (value_epilogue)
        out = project_out(z, kept, rpe_bias, out_proj_weight, out_proj_bias, n_head)
    else:
        out = finish_output(z, sigma, kept, lse, w_rpe_v, rpe_bias, out_proj_weight, out_proj_bias, q_invalid, n_head,
                            dropout_p)
    # (squeeze, not out[:, :, 0]: its backward is a view, a select's a zero fill and a copy)
    return (out.squeeze(2) if squeeze else out), (idx, masked)


from . import absorbed  # noqa: E402  (v33's path; it reads this module's functions at call time)
