"""Exact k-nearest-neighbour selection (KNARPE neighbour sets) in Triton.

Host entry point
----------------
``knn_select_triton(q_pose, kv_pose, k, kv_invalid=None, dist_limit=None)
-> (idx, masked)``

For every query ``i`` of batch ``b`` it returns the ``k`` keys ``j`` with the
smallest squared planar distance ``d2 = dx*dx + dy*dy`` (``dx = x_j - x_i``,
``dy = y_j - y_i``, fp32, no FMA contraction on CUDA) among the keys whose
``kv_invalid[b, j]`` is False, sorted by ascending ``(d2, j)``: at equal
``d2`` the lower key index comes first, exactly and deterministically.

Packed-key algorithm
--------------------
Each candidate is one int64 ``key = bits(d2) << 32 | j`` where ``bits(d2)``
is the fp32 bit pattern of ``d2`` read as an integer.  Non-negative floats
order like their bit patterns, so ordering the int64 keys orders by
``(d2, j)``.  NaN and +inf distances, and invalid keys, all get the bits of
+inf (``0x7F800000``): they come after every finite candidate (among
themselves by index) and are reported as masked.  Tile padding (``j >= N``)
and the initial contents of the running list are ``INT64_MAX`` so that any
real key beats them; a decoded ``j >= N`` is written as index 0 (masked).

Each program owns ``BLOCK_M`` query rows and keeps, in registers, a sorted
list of the ``KP = max(2, next_power_of_2(k))`` smallest keys seen so far.  It streams
the keys of its batch in tiles of ``BLOCK_N``; nothing of size ``[B, M, N]``
is ever stored.  Two variants of the inner loop exist:

* registers only (``knn_topk_packed``; the launcher uses it for k <= 16):
  per tile, build the ``[BLOCK_M, BLOCK_N]`` packed keys; skip the tile when
  no row has a key below its current k-th best (one ``min`` reduction and a
  scalar branch);
  otherwise reduce the tile to its ``KP`` smallest keys per row in
  *descending* order with a bitonic network (sort runs of ``KP`` in
  alternating directions, then repeatedly keep the element-wise minimum of
  neighbouring runs and re-merge, halving the width), take the element-wise
  minimum with the ascending running list (a bitonic sequence holding the
  ``KP`` smallest of the union) and bitonic-merge it back to ascending order;
* buffered (``knn_topk_packed_buffered``; the launcher uses it for k > 16):
  only the tile keys below the row's current k-th best are appended (prefix-sum
  positions) to a per-row candidate buffer in global scratch memory (it
  stays in L1/L2); when a buffer could overflow, and at the end, the buffer
  is merged into the list chunk by chunk with the same network.  A row sees
  about ``k * (1 + ln(N / k))`` candidates for keys in random order, so most
  of the sorting work disappears; the scratch is bounded by a persistent
  grid (programs loop over (batch, row-block) tiles).

Whole rows (the launcher's choice when a batch element has at most
``KNN_WHOLE_ROW_MAX_KEYS`` keys, 2048 by default, and the streaming plan would
leave most SMs idle: ``whole_rows_pay``): one program per query row
takes all of the row's keys as one tile, ``BLOCK_N = next_power_of_2(N)``,
so the registers-only helper runs its tile loop once and the whole selection
is one bitonic reduction spread over the program's warps.  The streaming
configs above give each program ``BLOCK_M`` rows and walk the keys tile by
tile, which leaves most SMs idle when a call has few query rows (HPTR's
streaming step selects for 40-64 rows at a time).  With ``KNN_THRESHOLD_ROWS``
(off by default until timed on a GPU) whole rows are selected threshold first
(``knn_topk_threshold``): a binary search on the distance bits finds the
k-th key, the k kept keys go to per-row scratch at prefix-sum positions, and
only those ``KP`` slots pass through the sorting network.

The networks work on a "hypercube" view of the rows: ``[BLOCK_M, 2, ..., 2]``
where axis ``1 + (LOG - 1 - b)`` is bit ``b`` of the position in the row.  A
compare-exchange across bit ``b`` gets each element's partner from a sum
over that size-2 axis (one lane/register exchange), then one compare and a
``where``; everything stays in registers.

Device helpers for fused kernels (all ``@triton.jit``)
------------------------------------------------------
``knn_topk_packed(qx, qy, kv_pose_ptr, kv_invalid_ptr, N, K, stride_kn,
stride_kc, stride_in, HAS_INVALID: tl.constexpr, KP: tl.constexpr,
BLOCK_N: tl.constexpr, EXACT_D2: tl.constexpr) -> int64 [BLOCK_M, KP]``
    The whole streaming selection for a block of query rows (see its
    docstring).  Decode the result with ``knn_decode``.
``knn_topk_packed_buffered(..., buf_ptr, HAS_INVALID, KP, BLOCK_N, CAP,
EXACT_D2)``
    The faster variant with a per-program int64 scratch buffer.
``knn_tile_keys(...)``, ``knn_merge_tile(best, keys, KP)``,
``knn_decode(best, N, lim2, HAS_LIMIT)`` are the pieces they are built from.

Inputs of dtype float16 / bfloat16 / float64 are read as they are and cast
to fp32 inside the kernel before any arithmetic (the same values as
``tensor.float()``).  Non-contiguous inputs are handled through strides; no
copies are made.  The kernel uses int32 offsets *inside* one batch element
(needs ``N * stride_kn`` and ``M * stride_qm`` below 2**31) and int64 offsets
for the batch and output offsets.
"""

from __future__ import annotations

import numbers
import os

import torch
import triton
import triton.language as tl
from triton.language.extra import libdevice

from ..dispatch import graph_mode_on

__all__ = [
    "knn_select_triton",
    "knn_topk_packed",
    "knn_topk_packed_buffered",
    "knn_topk_threshold",
    "knn_buffer_cap",
    "knn_tile_keys",
    "knn_merge_tile",
    "knn_decode",
    "knn_launch_config",
    "knn_launch_plan",
    "knn_whole_row_config",
    "whole_rows_pay",
    "MAX_K",
]

#: Largest supported k (a sorted list of next_power_of_2(k) keys per row lives in registers).
MAX_K = 4096

# Bits of +inf as int32: the sort key of invalid / non-finite candidates.
_INF_BITS = tl.constexpr(0x7F800000)
# Padding / initial key: larger than every real key.
_PAD_KEY = tl.constexpr(0x7FFFFFFFFFFFFFFF)


# --------------------------------------------------------------------------
# compile-time helpers
# --------------------------------------------------------------------------
@triton.constexpr_function
def _ilog2(n):
    r = 0
    while (1 << r) < n:
        r += 1
    return r


@triton.constexpr_function
def _cube_shape(rows, log):
    # [rows, 2, 2, ..., 2] with `log` twos: the hypercube view of [rows, 2**log]
    return [rows] + [2] * log


@triton.constexpr_function
def _bit_shape(log, bit):
    # broadcastable shape selecting hypercube axis of position bit `bit`
    return [1] + [1] * (log - 1 - bit) + [2] + [1] * bit


# --------------------------------------------------------------------------
# bitonic network on the hypercube view
# --------------------------------------------------------------------------
@triton.jit
def _bit_of_pos(LOG: tl.constexpr, BIT: tl.constexpr):
    """int32 tensor (broadcastable to the cube) = bit BIT of the row position."""
    return tl.reshape(tl.arange(0, 2), _bit_shape(LOG, BIT))


@triton.jit
def _cmp_swap(h, LOG: tl.constexpr, BIT: tl.constexpr, flip):
    """Compare-exchange the element pairs whose positions differ in bit BIT.

    Where ``flip`` is 0 the lower position receives the smaller key
    (ascending); where it is 1 the larger (descending).  ``flip`` is a python
    0/1 or an int32 tensor broadcastable to ``h``.
    """
    # The sum over the size-2 axis is a + b (wrapping int64 arithmetic, exact
    # modulo 2**64); minus itself gives each element its partner: one exchange
    # between the two lanes / registers.  (tl.sum rather than tl.xor_sum: the
    # interpreter runs xor_sum element by element in python, ~20x slower.)
    partner = tl.sum(h, axis=LOG - BIT, keep_dims=True) - h
    take_hi = (_bit_of_pos(LOG, BIT) ^ flip) != 0
    return tl.where((h > partner) != take_hi, partner, h)


@triton.jit
def _merge_runs(h, LOG: tl.constexpr, L: tl.constexpr, flip):
    """Sort every bitonic run of 2**L consecutive keys (direction ``flip``)."""
    for t in tl.static_range(L):
        h = _cmp_swap(h, LOG, L - 1 - t, flip)
    return h


@triton.jit
def _sort_runs(h, LOG: tl.constexpr, L: tl.constexpr, LAST_FLIP: tl.constexpr):
    """Sort every run of 2**L consecutive keys.

    Runs alternate ascending / descending with bit L of the position when
    L < LOG; when L == LOG the single run is sorted in direction LAST_FLIP.
    """
    for s in tl.static_range(1, L + 1):
        if s < LOG:
            flip = _bit_of_pos(LOG, s)
        else:
            flip = LAST_FLIP
        for t in tl.static_range(s):
            h = _cmp_swap(h, LOG, s - 1 - t, flip)
    return h


@triton.jit
def _smallest_desc(keys, LOG_KP: tl.constexpr):
    """[BM, BN] keys -> cube [BM, 2**LOG_KP]: each row's 2**LOG_KP smallest
    keys, sorted descending.  BN must be a power of two >= 2**LOG_KP."""
    BM: tl.constexpr = keys.shape[0]
    LOG_N: tl.constexpr = _ilog2(keys.shape[1])
    if LOG_KP == 0:
        return tl.min(keys, axis=1)
    h = tl.reshape(keys, _cube_shape(BM, LOG_N))
    h = _sort_runs(h, LOG_N, LOG_KP, 1)
    # Halve the width: min of an ascending run and the descending run next to
    # it is a bitonic run holding the smallest 2**LOG_KP keys of both.
    for r in tl.static_range(LOG_N - LOG_KP):
        h = tl.min(h, axis=LOG_N - r - LOG_KP)
        if LOG_N - r - 1 > LOG_KP:
            flip = _bit_of_pos(LOG_N - r - 1, LOG_KP)
        else:
            flip = 1
        h = _merge_runs(h, LOG_N - r - 1, LOG_KP, flip)
    return h


@triton.jit
def _merge_tile_cube(best, keys, LOG_KP: tl.constexpr):
    """best: ascending cube [BM, 2**LOG_KP]; keys: [BM, BN] -> new best cube."""
    cand = _smallest_desc(keys, LOG_KP)
    return _merge_runs(tl.minimum(best, cand), LOG_KP, LOG_KP, 0)


# --------------------------------------------------------------------------
# public device helpers
# --------------------------------------------------------------------------
@triton.jit
def knn_tile_keys(qx, qy, kv_pose_ptr, kv_invalid_ptr, n0, N, stride_kn, stride_kc, stride_in,
                  HAS_INVALID: tl.constexpr, BLOCK_N: tl.constexpr, EXACT_D2: tl.constexpr):
    """Packed keys of key tile ``n0 .. n0 + BLOCK_N`` for a block of queries.

    qx, qy: fp32 [BLOCK_M].  kv_pose_ptr / kv_invalid_ptr: already offset to
    the batch element; key j is read at ``kv_pose_ptr + j*stride_kn`` (x) and
    ``+ stride_kc`` (y), any float dtype (cast to fp32), invalid flag (bool)
    at ``kv_invalid_ptr + j*stride_in`` when HAS_INVALID.  EXACT_D2 (use
    True on CUDA, False under TRITON_INTERPRET) computes d2 with
    round-to-nearest multiplies/adds that the compiler can not contract into
    an FMA, so d2 matches ``dx*dx + dy*dy`` evaluated op by op in torch.

    Returns int64 [BLOCK_M, BLOCK_N]: ``bits(d2) << 32 | j``; NaN / inf
    distances and invalid keys use the bits of +inf, ``j >= N`` is INT64_MAX.
    """
    offs = n0 + tl.arange(0, BLOCK_N)
    in_range = offs < N
    key_ptr = kv_pose_ptr + offs * stride_kn
    kx = tl.load(key_ptr, mask=in_range, other=0.0).to(tl.float32)
    ky = tl.load(key_ptr + stride_kc, mask=in_range, other=0.0).to(tl.float32)
    dx = kx[None, :] - qx[:, None]
    dy = ky[None, :] - qy[:, None]
    if EXACT_D2:
        d2 = libdevice.add_rn(libdevice.mul_rn(dx, dx), libdevice.mul_rn(dy, dy))
    else:
        d2 = dx * dx + dy * dy
    # |bits| then clamp: every NaN (either sign) and +inf -> +inf bits.
    bits = tl.minimum(d2.to(tl.int32, bitcast=True) & 0x7FFFFFFF, _INF_BITS)
    if HAS_INVALID:
        bad = tl.load(kv_invalid_ptr + offs * stride_in, mask=in_range, other=1)
        bits = tl.where((bad != 0)[None, :], _INF_BITS, bits)
    keys = (bits.to(tl.int64) << 32) | offs.to(tl.int64)[None, :]
    return tl.where(in_range[None, :], keys, _PAD_KEY)


@triton.jit
def knn_merge_tile(best, keys, KP: tl.constexpr):
    """Merge tile keys into a running list.

    best: int64 [BM, KP] sorted ascending (start from INT64_MAX everywhere);
    keys: int64 [BM, BN], BN a power of two >= KP, any order.
    Returns the KP smallest keys of both, int64 [BM, KP] sorted ascending.
    """
    BM: tl.constexpr = best.shape[0]
    LOG_KP: tl.constexpr = _ilog2(KP)
    cube = tl.reshape(best, _cube_shape(BM, LOG_KP))
    cube = _merge_tile_cube(cube, keys, LOG_KP)
    return tl.reshape(cube, [BM, KP])


@triton.jit
def _kth_key(best, K):
    """Key at (0-based) position K-1 of ascending rows best [BM, KP]."""
    cols = tl.arange(0, best.shape[1])
    return tl.max(tl.where((cols < K)[None, :], best, -1), axis=1)


@triton.jit
def knn_topk_packed(qx, qy, kv_pose_ptr, kv_invalid_ptr, N, K, stride_kn, stride_kc, stride_in,
                    HAS_INVALID: tl.constexpr, KP: tl.constexpr, BLOCK_N: tl.constexpr,
                    EXACT_D2: tl.constexpr):
    """Streaming exact top-k selection for a block of query rows, registers only.

    Signature::

        knn_topk_packed(qx, qy, kv_pose_ptr, kv_invalid_ptr, N, K,
                        stride_kn, stride_kc, stride_in,
                        HAS_INVALID: tl.constexpr, KP: tl.constexpr,
                        BLOCK_N: tl.constexpr, EXACT_D2: tl.constexpr)
            -> int64 [BLOCK_M, KP]

    qx, qy          fp32 [BLOCK_M] query coordinates (BLOCK_M = qx.shape[0],
                    a power of two, 1 allowed: load with ``tl.arange(0, 1)``).
                    Give padding rows NaN: they then stop forcing merges
                    after the first tile.
    kv_pose_ptr     pointer to the pose of key 0 of this batch element (x at
                    +0, y at +stride_kc, key j at +j*stride_kn); any float
                    dtype (cast to fp32).
    kv_invalid_ptr  pointer to the bool flag of key 0 (key j at
                    +j*stride_in); not read when HAS_INVALID is False (pass
                    any pointer).
    N               number of keys (int32).
    K               number of neighbours wanted, 1 <= K <= KP (runtime int).
    KP              power of two >= K: the list length kept in registers
                    (use >= 2 on GPU: KP == 1 is correct but spills).
    BLOCK_N         key tile, power of two >= KP.
    EXACT_D2        True on CUDA (no FMA in d2, bit-exact vs torch);
                    False under the interpreter (libdevice is unavailable).

    Returns the smallest packed keys ``bits(d2) << 32 | j`` of each row,
    sorted ascending, i.e. by (d2, j).  Slots 0 .. K-1 are exact: slot c of
    the answer is slot c of this list (slots K .. KP-1 are not meaningful).
    If N < K the tail holds INT64_MAX padding (decoded as masked, index 0).
    Decode with ``knn_decode``.

    Per tile: packed keys, then the tile is skipped unless some row has a
    key below its current K-th best; otherwise bitonic reduce + merge
    (module docstring).  Cost per key ~ log2(KP)**2 / 2 compare-exchanges.
    """
    BM: tl.constexpr = qx.shape[0]
    LOG_KP: tl.constexpr = _ilog2(KP)
    tl.static_assert(BLOCK_N >= KP, "BLOCK_N must be >= KP")
    best = tl.full(_cube_shape(BM, LOG_KP), _PAD_KEY, tl.int64)
    thr = tl.full([BM], _PAD_KEY, tl.int64)  # current K-th best of each row
    for n0 in range(0, N, BLOCK_N):
        keys = knn_tile_keys(qx, qy, kv_pose_ptr, kv_invalid_ptr, n0, N, stride_kn, stride_kc, stride_in,
                             HAS_INVALID, BLOCK_N, EXACT_D2)
        beats = (tl.min(keys, axis=1) < thr).to(tl.int32)
        if tl.max(beats, axis=0) > 0:
            best = _merge_tile_cube(best, keys, LOG_KP)
            thr = _kth_key(tl.reshape(best, [BM, KP]), K)
    return tl.reshape(best, [BM, KP])


@triton.constexpr_function
def _chunk_width(kp):
    # width of the buffer chunks merged at a flush (power of two >= KP)
    return max(kp, 32)


@triton.jit
def _flush_candidates(best, thr, row_buf, count, K, KP: tl.constexpr):
    """Merge the buffered candidates row_buf[r, 0:count[r]] into best, chunk by chunk."""
    CW: tl.constexpr = _chunk_width(KP)
    cols = tl.arange(0, CW)
    tl.debug_barrier()  # make the candidate stores of all threads visible
    for c0 in range(0, tl.max(count, axis=0), CW):
        cand = tl.load(row_buf + c0 + cols[None, :], mask=(c0 + cols)[None, :] < count[:, None],
                       other=_PAD_KEY)
        beats = (tl.min(cand, axis=1) < thr).to(tl.int32)
        if tl.max(beats, axis=0) > 0:
            best = knn_merge_tile(best, cand, KP)
            thr = _kth_key(best, K)
    tl.debug_barrier()  # all reads done before the buffer is written again
    return best, thr


@triton.jit
def knn_topk_packed_buffered(qx, qy, kv_pose_ptr, kv_invalid_ptr, N, K, stride_kn, stride_kc, stride_in,
                             buf_ptr, HAS_INVALID: tl.constexpr, KP: tl.constexpr, BLOCK_N: tl.constexpr,
                             CAP: tl.constexpr, EXACT_D2: tl.constexpr):
    """Streaming exact top-k with a candidate buffer in (L2-resident) scratch.

    Signature::

        knn_topk_packed_buffered(qx, qy, kv_pose_ptr, kv_invalid_ptr, N, K,
                                 stride_kn, stride_kc, stride_in, buf_ptr,
                                 HAS_INVALID: tl.constexpr, KP: tl.constexpr,
                                 BLOCK_N: tl.constexpr, CAP: tl.constexpr,
                                 EXACT_D2: tl.constexpr)
            -> int64 [BLOCK_M, KP]

    Same arguments and result as ``knn_topk_packed`` plus:

    buf_ptr   int64 scratch of this program, BLOCK_M * CAP elements (row r
              at buf_ptr + r*CAP); owned by the program for the duration of
              the call, contents on entry do not matter.  Reuse it across
              calls of the same program freely.
    CAP       buffer row length, >= KP + BLOCK_N (``knn_buffer_cap``); not
              necessarily a power of two.
    BLOCK_N   any power of two (no need to be >= KP).

    Only keys below the row's current K-th best ("candidates") are kept:
    they are appended to the row's buffer (prefix-sum positions) and the
    buffer is merged into the sorted list with the bitonic network once some
    row's buffer could overflow on the next tile, and at the end.  With
    random key order a row sees about K * (1 + ln(N / K)) candidates, so the
    sorting work drops from O(N log^2 KP) to O(candidates log^2 KP).  Uses
    ``tl.debug_barrier`` (CTA barrier) around each merge: call it from
    uniform control flow.
    """
    BM: tl.constexpr = qx.shape[0]
    tl.static_assert(CAP >= KP + BLOCK_N, "CAP must be >= KP + BLOCK_N")
    row_buf = buf_ptr + tl.arange(0, BM)[:, None] * CAP
    best = tl.full([BM, KP], _PAD_KEY, tl.int64)
    thr = tl.full([BM], _PAD_KEY, tl.int64)  # current K-th best of each row
    count = tl.zeros([BM], dtype=tl.int32)  # buffered candidates per row
    for n0 in range(0, N, BLOCK_N):
        keys = knn_tile_keys(qx, qy, kv_pose_ptr, kv_invalid_ptr, n0, N, stride_kn, stride_kc, stride_in,
                             HAS_INVALID, BLOCK_N, EXACT_D2)
        is_cand = keys < thr[:, None]
        n_cand = tl.sum(is_cand.to(tl.int32), axis=1)
        if tl.max(n_cand, axis=0) > 0:
            pos = count[:, None] + tl.cumsum(is_cand.to(tl.int32), axis=1) - 1
            tl.store(row_buf + pos, keys, mask=is_cand)
            count = count + n_cand
            if tl.max(count, axis=0) > CAP - BLOCK_N:
                best, thr = _flush_candidates(best, thr, row_buf, count, K, KP)
                count = tl.zeros([BM], dtype=tl.int32)
    if tl.max(count, axis=0) > 0:
        best, thr = _flush_candidates(best, thr, row_buf, count, K, KP)
    return best


@triton.jit
def knn_topk_threshold(qx, qy, kv_pose_ptr, kv_invalid_ptr, N, K, stride_kn, stride_kc, stride_in, buf_ptr,
                       HAS_INVALID: tl.constexpr, KP: tl.constexpr, BLOCK_N: tl.constexpr, EXACT_D2: tl.constexpr):
    """Exact top-k of rows whose keys fit one tile (N <= BLOCK_N), threshold first.

    Same arguments and result as ``knn_topk_packed`` (int64 [BLOCK_M, KP], ascending; slots
    0 .. K-1 exact) plus ``buf_ptr``: int64 scratch of this program, BLOCK_M * KP elements (row r
    at buf_ptr + r * KP), contents on entry irrelevant. Instead of reducing the whole tile
    through the bitonic network (~72 stages over BLOCK_N keys at KP = 512, BLOCK_N = 2048):

    1. a threshold T on the d2 bits with fewer than K keys below it and at least K at or below:
       a binary search over the 31 bits (each step one count of the keys at or below the
       midpoint), stopped early where exactly K keys are at or below the midpoint;
    2. the K keys kept: those with bits below T, then those at T in index order (a prefix count)
       until K (ties to the lower index, as everywhere); written to the row's scratch at their
       prefix-sum positions;
    3. the KP scratch slots (those past K padding) sorted by the network (45 stages at KP = 512).

    Packed keys order as (d2, j), so the result equals the network's. Uses ``tl.debug_barrier``
    (CTA barrier) between the scratch stores and loads: call it from uniform control flow.
    """
    BM: tl.constexpr = qx.shape[0]
    LOG_KP: tl.constexpr = _ilog2(KP)
    tl.static_assert(BLOCK_N >= KP, "BLOCK_N must be >= KP")
    keys = knn_tile_keys(qx, qy, kv_pose_ptr, kv_invalid_ptr, 0, N, stride_kn, stride_kc, stride_in,
                         HAS_INVALID, BLOCK_N, EXACT_D2)
    bits = (keys >> 32).to(tl.int32)  # d2 bits; +inf bits for invalid keys, 0x7FFFFFFF for padding
    # a threshold T with count(bits < T) < K <= count(bits <= T): the smallest t with
    # count(bits <= t) >= K (every row has BLOCK_N >= K keys, padding included), or sooner any t
    # with exactly K keys at or below it (random scenes: ~16 of the 31 steps at 1128 keys, k = 360)
    lo = tl.zeros([BM], dtype=tl.int32)
    hi = tl.full([BM], 0x7FFFFFFF, tl.int32)
    active = lo < hi
    while tl.max(active.to(tl.int32), axis=0) > 0:  # a reduction: uniform over the program
        mid = lo + (hi - lo) // 2
        count = tl.sum((bits <= mid[:, None]).to(tl.int32), axis=1)
        exact = active & (count == K)
        hi = tl.where(active & (count >= K), mid, hi)
        lo = tl.where(exact, mid, tl.where(active & (count < K), mid + 1, lo))
        active = active & (lo < hi)
    below = bits < hi[:, None]
    at = bits == hi[:, None]
    room = K - tl.sum(below.to(tl.int32), axis=1)  # >= 1 keys at the threshold to keep
    keep = below | (at & (tl.cumsum(at.to(tl.int32), axis=1) <= room[:, None]))
    pos = tl.cumsum(keep.to(tl.int32), axis=1) - 1
    row_buf = buf_ptr + tl.arange(0, BM)[:, None] * KP
    tl.store(row_buf + pos, keys, mask=keep)
    tl.debug_barrier()  # make every thread's stores visible before the reload
    cols = tl.arange(0, KP)
    kept = tl.load(row_buf + cols[None, :], mask=(cols < K)[None, :], other=_PAD_KEY)
    tl.debug_barrier()  # all reads done before a later call of this program writes the scratch
    cube = _sort_runs(tl.reshape(kept, _cube_shape(BM, LOG_KP)), LOG_KP, LOG_KP, 0)
    return tl.reshape(cube, [BM, KP])


@triton.jit
def knn_decode(best, N, lim2, HAS_LIMIT: tl.constexpr):
    """Decode packed keys.

    best: int64 [BM, KP]; lim2: fp32 [BM] squared limit ``lim * |lim|``
    (ignored unless HAS_LIMIT).  Returns (idx int64 [BM, KP] in [0, N),
    masked int1 [BM, KP]); masked = invalid / non-finite / padding, or
    ``d2 > lim2`` (NaN lim2 masks nothing).
    """
    hi = best >> 32
    j = best - (hi << 32)
    masked = hi >= _INF_BITS
    if HAS_LIMIT:
        d2 = hi.to(tl.int32).to(tl.float32, bitcast=True)
        masked = masked | (d2 > lim2[:, None])
    idx = tl.where(j < N, j, 0)
    return idx, masked


# --------------------------------------------------------------------------
# standalone kernel
# --------------------------------------------------------------------------
@triton.jit
def _knn_select_kernel(
    q_ptr, kv_ptr, inv_ptr, lim_ptr, idx_ptr, msk_ptr, buf_ptr,
    M, N, K, lim_value, num_m_blocks, num_tiles,
    stride_qb, stride_qm, stride_qc,
    stride_kb, stride_kn, stride_kc,
    stride_ib, stride_in,
    stride_lb, stride_lm, split_len, part_ptr, q_inv_ptr, stride_qib, stride_qim,
    HAS_INVALID: tl.constexpr, LIMIT_MODE: tl.constexpr, HAS_Q_INVALID: tl.constexpr, EXACT_D2: tl.constexpr,
    BUFFERED: tl.constexpr, KP: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    CAP: tl.constexpr, SPLIT: tl.constexpr, THRESHOLD: tl.constexpr,
):
    """SPLIT: program (p, s) selects among keys s * split_len .. (s + 1) * split_len only and
    writes its packed sorted list (global key indices) to part_ptr [S, B * M, KP] for
    _knn_merge_splits_kernel; else it decodes and stores the selection. THRESHOLD: rows whose
    keys fit one tile, selected threshold first (``knn_topk_threshold``, CAP = KP)."""
    # persistent: program p handles (batch, row-block) tiles p, p + P, ...
    pid = tl.program_id(0)
    pid_s = tl.program_id(1)
    buf = buf_ptr + (pid_s * tl.num_programs(0) + pid).to(tl.int64) * (BLOCK_M * CAP)
    offs_c = tl.arange(0, KP)
    n_start = pid_s * split_len
    if SPLIT:
        n_here = tl.minimum(N - n_start, split_len)
    else:
        n_here = N
    for tile in range(pid, num_tiles, tl.num_programs(0)):
        pid_b = (tile // num_m_blocks).to(tl.int64)
        offs_m = (tile % num_m_blocks) * BLOCK_M + tl.arange(0, BLOCK_M)
        row_ok = offs_m < M

        q_row = q_ptr + pid_b * stride_qb + offs_m * stride_qm
        qx = tl.load(q_row, mask=row_ok, other=float("nan")).to(tl.float32)
        qy = tl.load(q_row + stride_qc, mask=row_ok, other=float("nan")).to(tl.float32)

        kv_b = kv_ptr + pid_b * stride_kb + n_start * stride_kn
        inv_b = inv_ptr + pid_b * stride_ib + n_start * stride_in
        if THRESHOLD:
            best = knn_topk_threshold(qx, qy, kv_b, inv_b, n_here, K, stride_kn, stride_kc, stride_in, buf,
                                      HAS_INVALID, KP, BLOCK_N, EXACT_D2)
        elif BUFFERED:
            best = knn_topk_packed_buffered(qx, qy, kv_b, inv_b, n_here, K, stride_kn, stride_kc, stride_in, buf,
                                            HAS_INVALID, KP, BLOCK_N, CAP, EXACT_D2)
        else:
            best = knn_topk_packed(qx, qy, kv_b, inv_b, n_here, K, stride_kn, stride_kc, stride_in,
                                   HAS_INVALID, KP, BLOCK_N, EXACT_D2)
        if SPLIT:
            # local key index -> global (padding stays the largest key); slots past K dropped
            best = tl.where((best == _PAD_KEY) | (offs_c >= K)[None, :], _PAD_KEY, best + n_start)
            rows = (num_tiles // num_m_blocks) * M  # B * M
            part = part_ptr + (pid_s.to(tl.int64) * rows + pid_b * M + offs_m)[:, None] * KP + offs_c[None, :]
            tl.store(part, best, mask=row_ok[:, None])
        else:
            _store_selection(best, pid_b, offs_m, row_ok, lim_ptr, stride_lb, stride_lm, lim_value, idx_ptr,
                             msk_ptr, M, N, K, LIMIT_MODE, q_inv_ptr, stride_qib, stride_qim, HAS_Q_INVALID)


@triton.jit
def _store_selection(best, pid_b, offs_m, row_ok, lim_ptr, stride_lb, stride_lm, lim_value, idx_ptr, msk_ptr,
                     M, N, K, LIMIT_MODE: tl.constexpr, q_inv_ptr, stride_qib, stride_qim,
                     HAS_Q_INVALID: tl.constexpr):
    """Decode sorted packed lists best [BLOCK_M, KP] of rows offs_m of batch pid_b (the distance
    limit applied; every slot of a query flagged in q_invalid masked) and store the first K
    slots into idx / masked [B, M, K]."""
    BLOCK_M: tl.constexpr = best.shape[0]
    offs_c = tl.arange(0, best.shape[1])
    if LIMIT_MODE == 2:
        lim = tl.load(lim_ptr + pid_b * stride_lb + offs_m * stride_lm, mask=row_ok, other=0.0).to(tl.float32)
    else:
        lim = tl.full([BLOCK_M], lim_value, tl.float32)
    lim2 = lim * tl.abs(lim)
    idx, masked = knn_decode(best, N, lim2, LIMIT_MODE != 0)
    if HAS_Q_INVALID:
        q_bad = tl.load(q_inv_ptr + pid_b * stride_qib + offs_m * stride_qim, mask=row_ok, other=1)
        masked = masked | (q_bad != 0)[:, None]
    out = (pid_b * M + offs_m)[:, None] * K + offs_c[None, :]
    omask = row_ok[:, None] & (offs_c < K)[None, :]
    tl.store(idx_ptr + out, idx, mask=omask)
    tl.store(msk_ptr + out, masked, mask=omask)


@triton.jit
def _knn_merge_splits_kernel(part_ptr, lim_ptr, idx_ptr, msk_ptr, M, N, K, S, lim_value, num_m_blocks, num_tiles,
                             stride_lb, stride_lm, q_inv_ptr, stride_qib, stride_qim, LIMIT_MODE: tl.constexpr,
                             HAS_Q_INVALID: tl.constexpr, KP: tl.constexpr, BLOCK_M: tl.constexpr):
    """The selection of row block ``program_id(0)`` from the S per-split lists of
    _knn_select_kernel (SPLIT): each list holds its key range's K nearest, so the K smallest of
    their union are the K nearest of all keys (packed keys are distinct and order by (d2, j))."""
    tile = tl.program_id(0)
    pid_b = (tile // num_m_blocks).to(tl.int64)
    offs_m = (tile % num_m_blocks) * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = offs_m < M
    rows = (num_tiles // num_m_blocks) * M  # B * M
    offs_c = tl.arange(0, KP)
    best = tl.full([BLOCK_M, KP], _PAD_KEY, tl.int64)
    for split in range(0, S):
        part = tl.load(part_ptr + (split * rows + pid_b * M + offs_m)[:, None] * KP + offs_c[None, :],
                       mask=row_ok[:, None], other=_PAD_KEY)
        best = knn_merge_tile(best, part, KP)
    _store_selection(best, pid_b, offs_m, row_ok, lim_ptr, stride_lb, stride_lm, lim_value, idx_ptr, msk_ptr,
                     M, N, K, LIMIT_MODE, q_inv_ptr, stride_qib, stride_qim, HAS_Q_INVALID)


# --------------------------------------------------------------------------
# host side
# --------------------------------------------------------------------------
_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def knn_buffer_cap(kp: int, block_n: int) -> int:
    """Scratch row length (int64 elements) for knn_topk_packed_buffered."""
    return kp + block_n


def knn_launch_config(kp: int):
    """(BLOCK_M, BLOCK_N, num_warps, buffered) for list length ``kp`` (a power of two).

    Depends on KP only (never on M or N).  Measured on one H100 (random
    poses, fp32, torch 2.11 / triton 3.6): B16 M1024 N1024 k8 registers
    0.13 ms (buffered 0.22 ms); k36 buffered 0.16 ms (registers 0.59 ms);
    B4 M2048 N4096 k64 buffered 0.19 ms (registers 1.48 ms); B1 M512 N65536
    k1024 buffered 0.71 ms (registers 2.91 ms).  Small lists are cheap to
    merge, so the registers-only path wins there; larger lists use the
    candidate buffer.
    """
    if kp <= 16:
        return 64, 32, 4, False
    if kp <= 32:
        return 32, 64, 4, True
    if kp <= 64:
        return 16, 64, 4, True
    if kp <= 128:
        return 8, 128, 4, True
    if kp <= 256:
        return 4, 256, 4, True
    if kp <= 512:
        return 2, 256, 8, True
    if kp <= 1024:
        return 1, 512, 8, True
    return 1, 512, 16, True


# Whole rows: when a batch element has at most KNN_WHOLE_ROW_MAX_KEYS keys, each program can take one
# query row with all of its keys as one tile (padded to a power of two) and reduce it to the k
# nearest with one bitonic network; 0 = never (always the streaming configs above). The streaming
# configs give a program BLOCK_M rows and walk the keys tile by tile, merging only the keys that
# beat the running k-th best; a call with very few query rows then runs on a handful of programs,
# one tile after another. One row a program gives B * M programs and no tile loop, but sorts every
# key (~log2(KP)**2 / 2 compare-exchanges each) and pads N to a power of two. Measured (session 42,
# H200, graph replays, benchmarks/knn_ab.py): whole rows won only where the streaming plan had <= 5
# (batch, row-block) tiles (HPTR's lights to map, 40 x 1024 keys, k = 72: 56.9 -> 15.5 us; the
# agents' and lights' self-selections 11.7 -> 6.5-7.0 us), were even at 32-64 tiles and lost up to
# 3.7x beyond (agents to map at 512 agents 23.8 -> 87.0 us). So they are taken where the streaming
# plan would fill at most 1 / KNN_WHOLE_ROW_SM_SHARE of a GPU's SMs (<= 8 tiles on 132 SMs); 0 =
# always (any device; tests). KNARPE_KNN_WHOLE_ROW_MAX_KEYS / _SM_SHARE in the environment set them
# for a process and its children (A/B runs: benchmarks/knn_ab.py, benchmarks/gpu_ab.sh's NEW_ENV).
def _env_count(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None:
        return default
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {text!r}")
    return value


KNN_WHOLE_ROW_MAX_KEYS = _env_count("KNARPE_KNN_WHOLE_ROW_MAX_KEYS", 2048)
# Whole rows selected threshold first (``knn_topk_threshold``: the K-th key's distance bits by
# binary search, then only the K kept keys through the sorting network) instead of the whole
# padded row through it. Off until timed (benchmarks/knn_ab.py's "whole-row-threshold" plan):
# session 52's H100 spent 34.5 of the 112 us of anchor-to-all B = 1's bf16 graph in the selection
# (64 rows, 1128 keys, k = 360; the streaming plan there, whole rows within 9 % of it in session
# 42; a whole row pads to 2048 keys and takes ~72 network stages).
KNN_THRESHOLD_ROWS = _env_count("KNARPE_KNN_THRESHOLD_ROWS", 0) != 0
KNN_WHOLE_ROW_SM_SHARE = _env_count("KNARPE_KNN_WHOLE_ROW_SM_SHARE", 16)


def knn_whole_row_config(kp: int, n_keys: int):
    """(BLOCK_M = 1, BLOCK_N, num_warps, buffered = False) of the whole-row selection of ``n_keys``
    keys per row with list length ``kp``, or None where it cannot run (more keys than
    KNN_WHOLE_ROW_MAX_KEYS, or a longer list)."""
    if n_keys > KNN_WHOLE_ROW_MAX_KEYS or kp > KNN_WHOLE_ROW_MAX_KEYS:
        return None
    block_n = max(triton.next_power_of_2(n_keys), kp)
    # ~8 keys a thread: enough warps to spread the network, one row still fits one program
    return 1, block_n, max(1, min(8, block_n // 256)), False


def whole_rows_pay(streaming_tiles: int, device: torch.device) -> bool:
    """Whether a call whose streaming plan has ``streaming_tiles`` (batch, row-block) tiles takes
    whole rows instead (where knn_whole_row_config allows them): on a GPU, where those tiles would
    fill at most 1 / KNN_WHOLE_ROW_SM_SHARE of its SMs; anywhere when the share is 0. (The
    interpreter runs programs one after another: no SMs to fill.)"""
    if KNN_WHOLE_ROW_SM_SHARE == 0:
        return True
    return device.type == "cuda" and streaming_tiles * KNN_WHOLE_ROW_SM_SHARE <= sm_count(device)


def knn_launch_plan(k: int, B: int, M: int, N: int, device: torch.device):
    """(KP, BLOCK_M, BLOCK_N, num_warps, buffered, whole_row) of one selection call: the streaming
    config of the list length, or whole rows where knn_whole_row_config allows them and
    whole_rows_pay says they pay. (knn_select_triton launches it; benchmarks/knn_ab.py reports it.)"""
    # KP >= 2: a one-slot list compiles to poor code (register spills on sm_90)
    kp = max(2, triton.next_power_of_2(k))
    block_m, block_n, num_warps, buffered = knn_launch_config(kp)
    whole_row = knn_whole_row_config(kp, N)
    if whole_row is not None and whole_rows_pay(B * triton.cdiv(M, block_m), device):
        return (kp,) + whole_row + (True,)
    if not buffered:
        block_n = max(block_n, kp)
    return kp, block_m, block_n, num_warps, buffered, False


_SM_COUNT = {}


def sm_count(device: torch.device) -> int:
    """Streaming multiprocessors of a CUDA device, asked once per device (at the first call)."""
    key = device.index if device.index is not None else torch.cuda.current_device()
    if key not in _SM_COUNT:
        _SM_COUNT[key] = torch.cuda.get_device_properties(key).multi_processor_count
    return _SM_COUNT[key]


# Splitting each query block's keys over several programs, then merging their lists (one more
# launch): 1 = never (the default); None = inside ``dispatch.graph_mode()`` only, by knn_split_count's
# heuristic (eager calls are bound by the host's launch cost, session 2); an int > 1 forces that
# many splits (tests). Off since session 29 (H200, graphed 64-agent streaming step): the heuristic's
# splits cut the five selections from 134 to 84 us but the three merges cost 85 us (one program per
# row block, S sequential bitonic merges), the step went 1.197 -> 1.273 ms with v15 (of which the
# selection's part was +35 us).
KNN_SPLITS = 1
KNN_SPLIT_MIN_KEYS = 256  # keys per split at least (a guess: not yet timed on a GPU)


def knn_split_count(num_tiles: int, N: int, device: torch.device):
    """(splits, keys per split: N unsplit, else a multiple of 32) of one selection call with
    ``num_tiles`` row blocks; never more splits than about 2 programs per SM need."""
    want = KNN_SPLITS
    if want is None:
        if device.type != "cuda" or not graph_mode_on():
            return 1, N
        want = min(triton.cdiv(2 * sm_count(device), max(1, num_tiles)), max(1, N // KNN_SPLIT_MIN_KEYS))
    want = min(int(want), triton.cdiv(N, 32))
    if want <= 1:
        return 1, N
    split_len = triton.cdiv(triton.cdiv(N, want), 32) * 32
    return triton.cdiv(N, split_len), split_len


def _num_programs(device, num_tiles, num_warps):
    """Persistent grid size (bounds the scratch buffer)."""
    if device.type != "cuda":
        return min(num_tiles, 3)  # interpreter: still exercise the tile loop
    per_sm = max(1, 64 // num_warps)  # up to 64 resident warps per SM
    return min(num_tiles, sm_count(device) * per_sm)


def _check_knn_inputs(q_pose, kv_pose, k, kv_invalid, dist_limit, q_invalid=None):
    """Validate the arguments of knn_select_triton (raises TypeError/ValueError)."""
    for name, t in (("q_pose", q_pose), ("kv_pose", kv_pose)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of shape [B, *, 3], got {type(t).__name__}")
        if t.dim() != 3 or t.shape[-1] != 3:
            raise ValueError(f"{name} must have shape [B, *, 3] (x, y, yaw), got {tuple(t.shape)}")
        if t.dtype not in _FLOAT_DTYPES:
            raise TypeError(f"{name} must be a float tensor (float16/bfloat16/float32/float64), got {t.dtype}")
    B, M = q_pose.shape[0], q_pose.shape[1]
    N = kv_pose.shape[1]
    if kv_pose.shape[0] != B:
        raise ValueError(f"kv_pose must have shape [B, N, 3] with B={B} as q_pose, got {tuple(kv_pose.shape)}")
    if kv_pose.device != q_pose.device:
        raise ValueError(f"kv_pose must be on the device of q_pose ({q_pose.device}), got {kv_pose.device}")
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise TypeError(f"k must be a positive int, got {type(k).__name__}")
    if k < 1:
        raise ValueError(f"k must be a positive int, got {k}")
    if k > MAX_K:
        raise ValueError(f"k must be at most {MAX_K}, got {k}")
    _check_mask("kv_invalid", kv_invalid, (B, N), "[B, N]", q_pose.device)
    if dist_limit is not None:
        if isinstance(dist_limit, torch.Tensor):
            if dist_limit.dtype not in _FLOAT_DTYPES:
                raise TypeError(f"dist_limit tensor must be a float tensor of shape [B, M]=[{B}, {M}], "
                                f"got {dist_limit.dtype}")
            if tuple(dist_limit.shape) != (B, M):
                raise ValueError(f"dist_limit tensor must have shape [B, M]=[{B}, {M}], "
                                 f"got {tuple(dist_limit.shape)}")
            if dist_limit.device != q_pose.device:
                raise ValueError(f"dist_limit must be on the device of q_pose ({q_pose.device}), "
                                 f"got {dist_limit.device}")
        elif isinstance(dist_limit, bool) or not isinstance(dist_limit, numbers.Real):
            raise TypeError(f"dist_limit must be None, a python float or a float tensor of shape "
                            f"[B, M]=[{B}, {M}], got {type(dist_limit).__name__}")
    _check_mask("q_invalid", q_invalid, (B, M), "[B, M]", q_pose.device)


def _check_mask(name, mask, shape, dims, device):
    """None, or a bool tensor of ``shape`` on ``device`` (raises TypeError/ValueError)."""
    if mask is None:
        return
    want = f"a bool tensor of shape {dims}=[{', '.join(map(str, shape))}]"
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{name} must be None or {want}, got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        raise TypeError(f"{name} must be {want}, got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {dims}=[{', '.join(map(str, shape))}], got {tuple(mask.shape)}")
    if mask.device != device:
        raise ValueError(f"{name} must be on the device of q_pose ({device}), got {mask.device}")


def _interpreter_active() -> bool:
    return os.environ.get("TRITON_INTERPRET") == "1"


def knn_select_triton(q_pose, kv_pose, k, kv_invalid=None, dist_limit=None, q_invalid=None):
    """Exact k-nearest keys of every query, by planar squared distance.

    Args:
        q_pose: [B, M, 3] float tensor (x, y, yaw); yaw is ignored.
        kv_pose: [B, N, 3] float tensor, same device.
        k: int, 1 <= k <= MAX_K (k > N allowed: the extra slots are masked).
        kv_invalid: None or bool [B, N]; True keys are never selected as
            unmasked neighbours.
        dist_limit: None, a python float, or a float [B, M] tensor.  A
            selected neighbour is masked iff ``d2 > lim * |lim|`` (fp32):
            negative masks everything, +inf and NaN mask nothing.
        q_invalid: None or bool [B, M]; every slot of a True query is masked
            (its indices are still the selection's).

    Returns:
        idx int64 [B, M, k] and masked bool [B, M, k].  Unmasked slots hold
        the nearest valid keys sorted by ascending (d2, j) (ties: lower j
        first); masked slots (too few valid / finite keys, or beyond the
        limit) hold some index in [0, N) (0 when N == 0).

    Any float dtype is accepted and cast to fp32 in the kernel; strided
    inputs are read through their strides.  CUDA tensors run the compiled
    kernel; CPU tensors need TRITON_INTERPRET=1 (set before triton and this
    module are imported).
    """
    _check_knn_inputs(q_pose, kv_pose, k, kv_invalid, dist_limit, q_invalid)
    k = int(k)
    device = q_pose.device
    if device.type == "cpu":
        if not _interpreter_active():
            raise RuntimeError(
                "knn_select_triton got CPU tensors: set TRITON_INTERPRET=1 (before importing triton) to run "
                "the Triton interpreter, or use the torch reference implementation")
        from triton.runtime.interpreter import InterpretedFunction

        if not isinstance(_knn_select_kernel, InterpretedFunction):
            raise RuntimeError(
                "TRITON_INTERPRET=1 was set after knarpe_kernels.triton.knn was imported; set it before "
                "importing triton, or use the torch reference implementation")
    elif device.type != "cuda":
        raise RuntimeError(f"knn_select_triton supports CUDA tensors (or CPU with TRITON_INTERPRET=1), "
                           f"got device {device}")

    B, M, _ = q_pose.shape
    N = kv_pose.shape[1]
    idx = torch.empty((B, M, k), dtype=torch.int64, device=device)
    masked = torch.empty((B, M, k), dtype=torch.bool, device=device)
    if B == 0 or M == 0:
        return idx, masked
    if N == 0:
        idx.zero_()
        masked.fill_(True)
        return idx, masked

    kp, block_m, block_n, num_warps, buffered, whole_row = knn_launch_plan(k, B, M, N, device)
    num_m_blocks = triton.cdiv(M, block_m)
    num_tiles = B * num_m_blocks
    nprog = _num_programs(device, num_tiles, num_warps)
    # a whole row is one tile already: nothing to split
    splits, split_len = (1, N) if whole_row else knn_split_count(num_tiles, N, device)
    threshold = whole_row and KNN_THRESHOLD_ROWS
    cap = knn_buffer_cap(kp, block_n) if buffered else (kp if threshold else 1)
    scratch = torch.empty(splits * nprog * block_m * cap if buffered or threshold else 1, dtype=torch.int64,
                          device=device)
    # per-split lists [S, B * M, KP] (packed keys), merged by _knn_merge_splits_kernel
    parts = torch.empty((splits, B * M, kp) if splits > 1 else (1,), dtype=torch.int64, device=device)

    if kv_invalid is not None:
        inv, has_inv, sib, sin = kv_invalid, True, kv_invalid.stride(0), kv_invalid.stride(1)
    else:
        inv, has_inv, sib, sin = kv_pose, False, 0, 0
    lim_value = 0.0
    if isinstance(dist_limit, torch.Tensor):
        lim_t, limit_mode, slb, slm = dist_limit, 2, dist_limit.stride(0), dist_limit.stride(1)
    else:
        lim_t, slb, slm = q_pose, 0, 0
        if dist_limit is None:
            limit_mode = 0
        else:
            limit_mode = 1
            # round to fp32 on the host; the kernel squares in fp32
            lim_value = float(torch.tensor(float(dist_limit), dtype=torch.float32))

    if q_invalid is not None:
        q_inv, has_q_inv, sqib, sqim = q_invalid, True, q_invalid.stride(0), q_invalid.stride(1)
    else:
        q_inv, has_q_inv, sqib, sqim = q_pose, False, 0, 0
    exact_d2 = device.type == "cuda" and torch.version.hip is None
    _knn_select_kernel[(nprog, splits)](
        q_pose, kv_pose, inv, lim_t, idx, masked, scratch,
        M, N, k, lim_value, num_m_blocks, num_tiles,
        q_pose.stride(0), q_pose.stride(1), q_pose.stride(2),
        kv_pose.stride(0), kv_pose.stride(1), kv_pose.stride(2),
        sib, sin, slb, slm, split_len, parts, q_inv, sqib, sqim,
        HAS_INVALID=has_inv, LIMIT_MODE=limit_mode, HAS_Q_INVALID=has_q_inv, EXACT_D2=exact_d2,
        BUFFERED=buffered, KP=kp, BLOCK_M=block_m, BLOCK_N=block_n, CAP=cap, SPLIT=splits > 1,
        THRESHOLD=threshold, num_warps=num_warps,
    )
    if splits > 1:
        _knn_merge_splits_kernel[(num_tiles,)](
            parts, lim_t, idx, masked, M, N, k, splits, lim_value, num_m_blocks, num_tiles, slb, slm,
            q_inv, sqib, sqim, LIMIT_MODE=limit_mode, HAS_Q_INVALID=has_q_inv, KP=kp, BLOCK_M=block_m,
            num_warps=num_warps)
    return idx, masked
