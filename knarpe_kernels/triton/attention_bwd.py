"""Fused KNARPE backward: gradients of the attention core w.r.t. q_scaled, qhat and kv_proj.

The core (``attention_fwd.attention_core_forward``) maps, per query row (b, m) and row
r = (g, h) of its G*H grouped queries,

    s_j   = q_gh . k_jh + q^_gh . rho_ij            alpha_j  = exp(s_j - lse_gh)
    a'_j  = alpha_j c_j,  c_j = keep_j / (1 - p)    (dropout; c_j = 1 without)
    z_gh  = sum_j a'_j v_jh      sigma_gh = sum_j a'_j rho_ij      kept_gh = sum_j a'_j

Given the upstream gradients dz, dsigma, dkept (and dlse, normally zero):

    da'_j  = dz_gh . v_jh + dsigma_gh . rho_ij + dkept_gh
    Delta  = sum_j alpha_j c_j da'_j = dz_gh . z_gh + dsigma_gh . sigma_gh + dkept_gh kept_gh
    ds_j   = alpha_j (c_j da'_j - Delta + dlse_gh)           (softmax backward, flash style)
    dq_gh  = sum_j ds_j k_jh          dq^_gh = sum_j ds_j rho_ij
    dk_jh += sum_g ds_(gh, j) q_gh    dv_jh += sum_g a'_(gh, j) dz_gh   (over queries that chose j)

Kernels:

* ``_bwd_query_kernel``: one program per query row (grid (M, B)), neighbours in
  BLOCK_K chunks exactly as the forward (``neighbour_chunk``: same validity rules and rho,
  dropout mask regenerated from the same Philox offsets). alpha is recomputed from the saved
  lse, Delta comes from the saved z / sigma / kept, so nothing per pair is saved by the forward.
  The four per-chunk products are tensor-core dots over the block-diagonal [GH_PAD, D] q and dz
  tiles (row (g, h) holds q_gh / dz_gh in head h's columns):
      s   = q_bd @ k^T + qhat @ rho^T            da' = dz_bd @ v^T + dsigma @ rho^T
      dq  += ds @ k,  dqhat += ds @ rho          dk  = ds^T @ q_bd,  dv = a'^T @ dz_bd
  dk / dv tiles go to a fp32 (fp64 for fp64) dkv_proj buffer with ``tl.atomic_add``; in the
  deterministic mode the kernel instead writes the per-pair coefficients ds and a' (2*G*H
  floats per pair, never D-wide), which
* ``_bwd_key_kernel`` (grid (N, B)) reduces per key in a fixed order over the
  transposed neighbour lists (a CSR built with a stable sort: bitwise reproducible).
* ``_bwd_heads_kernel`` replaces ``_bwd_query_kernel`` for G = 1 (H and d_head powers of two):
  the same formulas without dots (rows = heads, fp32 reductions on the CUDA cores; see the
  forward's heads kernel), the same atomics or coefficients.

For 16-bit compute dtypes dz and dsigma enter the da' dots as hi + lo bf16/fp16 pairs: da' is
followed by the cancellation da' - Delta, and single-rounded operands doubled the error of dq.
Everything saved for backward is a forward input or output: q_scaled, qhat, kv_proj, poses, the
selection, lse, z, sigma, kept (no [B, M, k, *] tensor); the deterministic mode allocates
2*G*H floats per pair for one backward call, plus the int64 CSR (2 per pair). Eager training
(``KnarpeCoreValue``: the core and y = z + W^v_h sigma as one node) saves y in place of z, and
sigma, which its kernels then never read (``SIGMA_DELTA=False``), in the compute dtype for dW^v;
so does ``attention_layer.KnarpeLayer``, the whole layer's eager training node built on the same
functions (v25).
"""

from __future__ import annotations

import os
from typing import Optional

import torch
import triton
import triton.language as tl
from torch.autograd.function import once_differentiable

from .. import reference
from ..dispatch import autotune_on, interpreter_on
from . import attention_fwd
from .attention_fwd import (_is_pow2, _next_pow2, attention_core_forward, chunked_row_dots, computed_once,
                            dropout_keep, frequency_table, head_rows, head_tile,
                            heads_chunk, mma, neighbour_chunk, neighbour_poses, neighbour_rows, pick_kernel,
                            prune_tile_configs, query_frame, round_to, rpe_tile, seed_tensor, store_head_rows,
                            store_or_add)

# Tests set this: every buffer the backward kernels must fully write starts as NaN, so an
# element a kernel fails to write shows up (the atomic accumulator always starts at zero).
POISON_OUTPUTS = False


def _out(shape, dtype, device):
    if not POISON_OUTPUTS:
        return torch.empty(shape, dtype=dtype, device=device)
    return torch.full(shape, float("nan"), dtype=dtype, device=device)


def _bwd_query_kernel(
    q_ptr, qhat_ptr, kv_ptr, q_pose_ptr, kv_pose_ptr, idx_ptr, masked_ptr, kv_invalid_ptr, f_xy_ptr,
    lse_ptr, z_ptr, sigma_ptr, kept_ptr, dz_ptr, dsigma_ptr, dkept_ptr, dlse_ptr,
    dq_ptr, dqhat_ptr, dkv_ptr, coef_ptr,
    M, N, K, dropout_p, seed_ptr, split_len,
    G: tl.constexpr, H: tl.constexpr, DH: tl.constexpr, D_PAD: tl.constexpr,
    D_RPE: tl.constexpr, U_PAD: tl.constexpr, GH_PAD: tl.constexpr, G_PAD: tl.constexpr,
    BLOCK_K: tl.constexpr, KP: tl.constexpr,
    HAS_INVALID: tl.constexpr, DROPOUT: tl.constexpr, DETERMINISTIC: tl.constexpr, SPLIT_HI_LO: tl.constexpr,
    DOT_PRECISION: tl.constexpr, DOT_UPCAST: tl.constexpr, ACC: tl.constexpr, COMPACT: tl.constexpr,
    DOT_CHUNK: tl.constexpr, SPLIT: tl.constexpr, SIGMA_DELTA: tl.constexpr,
    KV_ROW: tl.constexpr, V_COL: tl.constexpr, DKV_ROW: tl.constexpr, DV_COL: tl.constexpr,
):
    """KV_ROW / V_COL: kv's row stride and the column where v starts (2 D and D; D and 0 for v33's
    shared key tokens, rounded to the queries' dtype as they are loaded); DKV_ROW / DV_COL the same
    for dkv (D and 0 there: dk and dv of a token add into one row).
    COMPACT (as the forward's): row (g, h) holds only its own head's d_head columns of q, dz,
    z and dq, and the k / v products run per head on [BLOCK_K, d_head] tiles. DOT_CHUNK > 0 (as
    the forward's): the logits and da as dots over DOT_CHUNK columns (chunked_row_dots).
    Program (m, b, s) walks slots s * split_len .. (s + 1) * split_len of query m's list, as the
    heads kernel's; SPLIT: several programs share a query, so dq and dq-hat are fp32
    accumulators (zeroed) that each adds its part to."""
    D: tl.constexpr = H * DH
    GH: tl.constexpr = G * H
    R_PAD: tl.constexpr = 2 * U_PAD
    pid_m = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    pid_s = tl.program_id(2)
    row = pid_b * M + pid_m  # (b, m) as one int64 index, as in the forward

    r = tl.arange(0, GH_PAD)  # row (g, h) = g * H + h
    r_g = r // H
    r_h = r % H
    r_ok = r < GH
    d = tl.arange(0, D_PAD)
    d_ok = d < D
    c = tl.arange(0, R_PAD)
    c_ok = c < D_RPE

    # rows with no neighbour (lse = -inf; q_invalid rows are made so) contribute nothing and
    # their inputs are never read (they may hold NaN)
    lse = tl.load(lse_ptr + row * GH + r, mask=r_ok, other=-float("inf")).to(ACC)
    live = r_ok & (lse > -float("inf"))
    lse = tl.where(live, lse, 0.0)

    if COMPACT:
        dh = tl.arange(0, DH)  # one head's columns (head_tile)
    bd_off, own = head_rows(r_g, r_h, live, d, d_ok, D, DH, COMPACT)
    bd_off = row * (G * D) + bd_off
    q_bd = tl.load(q_ptr + bd_off, mask=own, other=0.0)
    dz_bd = tl.load(dz_ptr + bd_off, mask=own, other=0.0).to(ACC)
    z_bd = tl.load(z_ptr + bd_off, mask=own, other=0.0).to(ACC)
    rc_off = row * (GH * D_RPE) + r[:, None] * D_RPE + c[None, :]
    rc_mask = live[:, None] & c_ok[None, :]
    if DOT_CHUNK == 0:  # else chunked_row_dots reads q-hat a chunk at a time
        qhat = tl.load(qhat_ptr + rc_off, mask=rc_mask, other=0.0)
    dsig = tl.load(dsigma_ptr + rc_off, mask=rc_mask, other=0.0).to(ACC)
    dkept = tl.load(dkept_ptr + row * GH + r, mask=live, other=0.0).to(ACC)
    kept = tl.load(kept_ptr + row * GH + r, mask=live, other=0.0).to(ACC)
    dlse = tl.load(dlse_ptr + row * GH + r, mask=live, other=0.0).to(ACC)
    # Delta = sum_j a'_j da'_j from the forward's outputs; dlse enters with the opposite sign
    delta = tl.sum(dz_bd * z_bd, axis=1) + dkept * kept - dlse
    if SIGMA_DELTA:  # else z is z + W^v_h sigma, whose dz . z holds the dsigma . sigma term
        sig = tl.load(sigma_ptr + rc_off, mask=rc_mask, other=0.0).to(ACC)
        delta += tl.sum(dsig * sig, axis=1)
    # dot operands in the compute dtype. da' = dz . v + dsigma . rho is followed by the
    # cancellation da' - Delta with Delta taken in fp32: for 16-bit dtypes dz and dsigma go in as
    # hi + lo pairs (two dots each, ~16 mantissa bits), else their rounding dominates the error
    dz_c = dz_bd.to(q_bd.dtype)
    dsig_c = dsig.to(q_bd.dtype)
    if SPLIT_HI_LO:
        dz_lo = (dz_bd - dz_c.to(ACC)).to(q_bd.dtype)
        dsig_lo = (dsig - dsig_c.to(ACC)).to(q_bd.dtype)

    qx, qy, qyaw, cos_q, sin_q = query_frame(q_pose_ptr, row)
    kv_base = kv_ptr + pid_b * N * KV_ROW
    dkv_base = dkv_ptr + pid_b * N * DKV_ROW
    kv_pose_base = kv_pose_ptr + pid_b * N * 3

    if COMPACT:
        dq_acc = tl.zeros((GH_PAD, DH), ACC)
    else:
        dq_acc = tl.zeros((GH_PAD, D_PAD), ACC)
    dqhat_acc = tl.zeros((GH_PAD, R_PAD), ACC)
    if DROPOUT:
        seed = tl.load(seed_ptr)  # the forward's seed tensor: the same Philox stream
    for start in range(pid_s * split_len, tl.minimum(pid_s * split_len + split_len, K), BLOCK_K):
        # ---- the forward's chunk (the same function): selection, validity, rho, k and v ----
        if DOT_CHUNK > 0:
            j, valid, nbr, rx, ry, ryaw = neighbour_poses(
                start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_pose_base,
                qx, qy, qyaw, cos_q, sin_q, HAS_INVALID, BLOCK_K)
            rho = rpe_tile(rx, ry, ryaw, f_xy_ptr, D_RPE, U_PAD, BLOCK_K, qx.dtype)
            if not COMPACT:
                kv_mask = valid[:, None] & d_ok[None, :]
                k_tile = tl.load(kv_base + nbr[:, None] * KV_ROW + d[None, :], mask=kv_mask,
                                 other=0.0).to(q_bd.dtype)
                dkv_off = nbr[:, None] * DKV_ROW + d[None, :]
        elif COMPACT:
            j, valid, nbr, rho = neighbour_rows(
                start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_pose_base, f_xy_ptr,
                qx, qy, qyaw, cos_q, sin_q, HAS_INVALID, D_RPE, U_PAD, BLOCK_K)
        else:
            j, valid, nbr, rho, k_tile, v_tile = neighbour_chunk(
                start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_base, kv_pose_base, f_xy_ptr,
                qx, qy, qyaw, cos_q, sin_q, d, d_ok, KV_ROW, HAS_INVALID, V_COL, D_RPE, U_PAD, BLOCK_K)
            k_tile = k_tile.to(q_bd.dtype)  # (the same dtype but for v33's fp32 key tokens)
            v_tile = v_tile.to(q_bd.dtype)
            dkv_off = nbr[:, None] * DKV_ROW + d[None, :]
            kv_mask = valid[:, None] & d_ok[None, :]
        rho_c = round_to(computed_once(rho), q_ptr.dtype.element_ty)
        j_ok = j < K

        # ---- recompute the normalised weights; da'_j = dz . v_j + dsigma . rho_j + dkept ----
        if DOT_CHUNK > 0:  # fp32 / fp64 "ieee" dots over DOT_CHUNK columns at a time
            s, da = chunked_row_dots(q_ptr, qhat_ptr, dz_ptr, dsigma_ptr, row, kv_base, nbr, valid, rx, ry, ryaw,
                                     f_xy_ptr, r, r_g, r_h, live, D, H * D_RPE, KV_ROW, V_COL, G, H, DH, D_RPE, U_PAD,
                                     GH_PAD,
                                     BLOCK_K,
                                     DOT_CHUNK, ACC, True, DOT_PRECISION)
        elif COMPACT:
            s = mma(qhat, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)  # [GH_PAD, BLOCK_K]
            da = mma(dsig_c, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)
            if SPLIT_HI_LO:
                da += mma(dsig_lo, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)
            for hh in tl.static_range(H):  # each row keeps the products with its own head's k and v
                own_h = (r_h == hh)[:, None]
                k_h = head_tile(kv_base, nbr, valid, hh * DH, dh, KV_ROW).to(q_bd.dtype)
                v_h = head_tile(kv_base, nbr, valid, V_COL + hh * DH, dh, KV_ROW).to(q_bd.dtype)
                s += tl.where(own_h, mma(q_bd, tl.trans(k_h), DOT_PRECISION, DOT_UPCAST), 0.0)
                da_h = mma(dz_c, tl.trans(v_h), DOT_PRECISION, DOT_UPCAST)
                if SPLIT_HI_LO:
                    da_h += mma(dz_lo, tl.trans(v_h), DOT_PRECISION, DOT_UPCAST)
                da += tl.where(own_h, da_h, 0.0)
        else:
            s = mma(q_bd, tl.trans(k_tile), DOT_PRECISION, DOT_UPCAST)
            s += mma(qhat, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)  # [GH_PAD, BLOCK_K]
            da = mma(dz_c, tl.trans(v_tile), DOT_PRECISION, DOT_UPCAST)
            da += mma(dsig_c, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)
            if SPLIT_HI_LO:
                da += mma(dz_lo, tl.trans(v_tile), DOT_PRECISION, DOT_UPCAST)
                da += mma(dsig_lo, tl.trans(rho_c), DOT_PRECISION, DOT_UPCAST)
        pair_ok = live[:, None] & valid[None, :]
        alpha = tl.where(pair_ok, tl.exp(tl.where(pair_ok, s - lse[:, None], 0.0)), 0.0)
        da += dkept[:, None]
        if DROPOUT:
            keep = dropout_keep(seed, row, r[:, None], j[None, :], K, GH_PAD, dropout_p)
            a_drop = tl.where(keep, alpha / (1.0 - dropout_p), 0.0)  # a'
            da = tl.where(keep, da / (1.0 - dropout_p), 0.0)          # c_j da'_j
        else:
            a_drop = alpha
        ds = alpha * (da - delta[:, None])  # zero on masked slots and dead rows

        ds_c = ds.to(q_bd.dtype)
        if COMPACT:
            # dq rows of head hh from that head's keys, loaded again (L1) rather than kept live
            # since the logits: keeping them is the [BLOCK_K, D] tile the compact layout avoids
            for hh in tl.static_range(H):
                k_h = head_tile(kv_base, nbr, valid, hh * DH, dh, KV_ROW).to(q_bd.dtype)
                dq_acc += mma(tl.where((r_h == hh)[:, None], ds_c, 0.0).to(q_bd.dtype), k_h, DOT_PRECISION,
                              DOT_UPCAST)
        else:
            dq_acc += mma(ds_c, k_tile, DOT_PRECISION, DOT_UPCAST)
        dqhat_acc += mma(ds.to(rho_c.dtype), rho_c, DOT_PRECISION, DOT_UPCAST)

        if DETERMINISTIC:
            # per-pair coefficients for the key-centric pass: coef[pair] = [ds (GH), a' (GH)]
            coef_off = (row * K + j[None, :]) * (2 * GH) + r[:, None]
            coef_mask = r_ok[:, None] & j_ok[None, :]
            tl.store(coef_ptr + coef_off, ds, mask=coef_mask)
            tl.store(coef_ptr + coef_off + GH, a_drop, mask=coef_mask)
        elif COMPACT:
            # dk_jh = sum_g ds_(gh, j) q_gh over the rows of head hh only; dv likewise with dz
            a_c = a_drop.to(dz_c.dtype)
            for hh in tl.static_range(H):
                own_h = (r_h == hh)[:, None]
                dk = mma(tl.trans(tl.where(own_h, ds_c, 0.0).to(q_bd.dtype)), q_bd, DOT_PRECISION, DOT_UPCAST)
                dv = mma(tl.trans(tl.where(own_h, a_c, 0.0).to(dz_c.dtype)), dz_c, DOT_PRECISION, DOT_UPCAST)
                h_off = nbr[:, None] * DKV_ROW + hh * DH + dh[None, :]
                tl.atomic_add(dkv_base + h_off, dk, mask=valid[:, None], sem="relaxed")
                tl.atomic_add(dkv_base + h_off + DV_COL, dv, mask=valid[:, None], sem="relaxed")
        else:
            # dk_j = sum_g ds_(gh, j) q_gh: [BLOCK_K, GH_PAD] @ [GH_PAD, D]; dv likewise with dz
            dk = mma(tl.trans(ds_c), q_bd, DOT_PRECISION, DOT_UPCAST)
            dv = mma(tl.trans(a_drop.to(dz_c.dtype)), dz_c, DOT_PRECISION, DOT_UPCAST)
            tl.atomic_add(dkv_base + dkv_off, dk, mask=kv_mask, sem="relaxed")
            tl.atomic_add(dkv_base + dkv_off + DV_COL, dv, mask=kv_mask, sem="relaxed")

    store_head_rows(dq_ptr + row * (G * D), dq_acc, r_g, r_h, r_ok, d, d_ok, G, G_PAD, D, DH, ACC, COMPACT, SPLIT)
    store_or_add(dqhat_ptr + rc_off, dqhat_acc, r_ok[:, None] & c_ok[None, :], SPLIT)


def _bwd_heads_kernel(
    q_ptr, qhat_ptr, kv_ptr, q_pose_ptr, kv_pose_ptr, idx_ptr, masked_ptr, kv_invalid_ptr, f_xy_ptr,
    lse_ptr, z_ptr, sigma_ptr, kept_ptr, dz_ptr, dsigma_ptr, dkept_ptr, dlse_ptr,
    dq_ptr, dqhat_ptr, dkv_ptr, coef_ptr,
    M, N, K, dropout_p, seed_ptr, split_len,
    H: tl.constexpr, DH: tl.constexpr, D_RPE: tl.constexpr, U_PAD: tl.constexpr, GH_PAD: tl.constexpr,
    BLOCK_K: tl.constexpr, HAS_INVALID: tl.constexpr, DROPOUT: tl.constexpr, DETERMINISTIC: tl.constexpr,
    SPLIT: tl.constexpr, ACC: tl.constexpr, MANY_PROGRAMS: tl.constexpr, SIGMA_DELTA: tl.constexpr,
):
    """_bwd_query_kernel for G = 1 on the CUDA cores (see the forward's _knarpe_fwd_heads_kernel):
    rows are the H heads, every product is an fp32 [BLOCK_K, H, DH] or [BLOCK_K, H, d_rpe]
    reduction, accumulators are exactly [H, DH] and [d_rpe, H]. Same formulas, validity rules,
    dropout offsets and outputs (atomics into dkv, or the per-pair coefficients).

    Program (m, b, s) walks slots s * split_len .. (s + 1) * split_len of query m's list (grid
    axis 2; split_len a multiple of BLOCK_K, K for whole lists). SPLIT: several programs share a
    query, so dq and dq-hat are fp32 accumulators (zeroed) that each adds its part to; Delta
    needs only the query's own forward outputs, so every split recomputes it. MANY_PROGRAMS: the
    autotuner's grid class (attention_fwd.many_programs), unused in the body."""
    D: tl.constexpr = H * DH
    R_PAD: tl.constexpr = 2 * U_PAD
    pid_m = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    pid_s = tl.program_id(2)
    row = pid_b * M + pid_m

    h = tl.arange(0, H)
    dh = tl.arange(0, DH)
    d = tl.arange(0, D)
    d_ok = d < D
    c = tl.arange(0, R_PAD)
    c_ok = c < D_RPE

    lse = tl.load(lse_ptr + row * H + h).to(ACC)
    live = lse > -float("inf")  # heads with no neighbour: nothing is read, nothing flows
    lse = tl.where(live, lse, 0.0)
    hd_off = row * D + h[:, None] * DH + dh[None, :]
    hd_mask = live[:, None]
    q3 = tl.load(q_ptr + hd_off, mask=hd_mask, other=0.0).to(ACC)
    dz3 = tl.load(dz_ptr + hd_off, mask=hd_mask, other=0.0).to(ACC)
    z3 = tl.load(z_ptr + hd_off, mask=hd_mask, other=0.0).to(ACC)
    rc_off = row * (H * D_RPE) + h[None, :] * D_RPE + c[:, None]  # [R_PAD, H] (see heads_chunk)
    rc_mask = live[None, :] & c_ok[:, None]
    qhat = tl.load(qhat_ptr + rc_off, mask=rc_mask, other=0.0).to(ACC)
    dsig = tl.load(dsigma_ptr + rc_off, mask=rc_mask, other=0.0).to(ACC)
    dkept = tl.load(dkept_ptr + row * H + h, mask=live, other=0.0).to(ACC)
    kept = tl.load(kept_ptr + row * H + h, mask=live, other=0.0).to(ACC)
    dlse = tl.load(dlse_ptr + row * H + h, mask=live, other=0.0).to(ACC)
    delta = tl.sum(dz3 * z3, axis=1) + dkept * kept - dlse  # [H]
    if SIGMA_DELTA:  # as the query kernel's
        sig = tl.load(sigma_ptr + rc_off, mask=rc_mask, other=0.0).to(ACC)
        delta += tl.sum(dsig * sig, axis=0)

    qx, qy, qyaw, cos_q, sin_q = query_frame(q_pose_ptr, row)
    kv_base = kv_ptr + pid_b * N * (2 * D)
    dkv_base = dkv_ptr + pid_b * N * (2 * D)
    kv_pose_base = kv_pose_ptr + pid_b * N * 3

    dq_acc = tl.zeros((H, DH), ACC)
    dqhat_acc = tl.zeros((R_PAD, H), ACC)
    if DROPOUT:
        seed = tl.load(seed_ptr)
    for start in range(pid_s * split_len, tl.minimum(pid_s * split_len + split_len, K), BLOCK_K):
        j, valid, nbr, rho, k_tile, v_tile = neighbour_chunk(
            start, row, K, N, pid_b, idx_ptr, masked_ptr, kv_invalid_ptr, kv_base, kv_pose_base, f_xy_ptr,
            qx, qy, qyaw, cos_q, sin_q, d, d_ok, 2 * D, HAS_INVALID, D, D_RPE, U_PAD, BLOCK_K)
        rho_c, k3, v3, s = heads_chunk(rho, k_tile, v_tile, q3, qhat, q_ptr, H, DH, BLOCK_K, ACC)  # the forward's
        j_ok = j < K

        pair_ok = valid[:, None] & live[None, :]  # [BLOCK_K, H]
        alpha = tl.where(pair_ok, tl.exp(tl.where(pair_ok, s - lse[None, :], 0.0)), 0.0)
        da = tl.sum(v3 * dz3[None, :, :], axis=2) + tl.sum(rho_c[:, :, None] * dsig[None, :, :], axis=1)
        da += dkept[None, :]
        if DROPOUT:
            keep = dropout_keep(seed, row, h[None, :], j[:, None], K, GH_PAD, dropout_p)
            a_drop = tl.where(keep, alpha / (1.0 - dropout_p), 0.0)
            da = tl.where(keep, da / (1.0 - dropout_p), 0.0)
        else:
            a_drop = alpha
        ds = alpha * (da - delta[None, :])  # [BLOCK_K, H]; zero on masked slots and dead heads

        dq_acc += tl.sum(ds[:, :, None] * k3, axis=0)
        dqhat_acc += tl.sum(ds[:, None, :] * rho_c[:, :, None], axis=0)
        if DETERMINISTIC:
            coef_off = (row * K + j[:, None]) * (2 * H) + h[None, :]
            tl.store(coef_ptr + coef_off, ds, mask=j_ok[:, None])
            tl.store(coef_ptr + coef_off + H, a_drop, mask=j_ok[:, None])
        else:
            kv_off = nbr[:, None, None] * (2 * D) + h[None, :, None] * DH + dh[None, None, :]
            kv_mask = valid[:, None, None]
            tl.atomic_add(dkv_base + kv_off, ds[:, :, None] * q3[None, :, :], mask=kv_mask, sem="relaxed")
            tl.atomic_add(dkv_base + kv_off + D, a_drop[:, :, None] * dz3[None, :, :], mask=kv_mask, sem="relaxed")

    store_or_add(dq_ptr + row * D + h[:, None] * DH + dh[None, :], dq_acc, None, SPLIT)
    store_or_add(dqhat_ptr + rc_off, dqhat_acc, c_ok[:, None], SPLIT)


def _bwd_key_kernel(
    q_ptr, dz_ptr, coef_ptr, order_ptr, offsets_ptr, dkv_ptr, N, K,
    G: tl.constexpr, H: tl.constexpr, DH: tl.constexpr, H_PAD: tl.constexpr, BLOCK_P: tl.constexpr,
    ACC: tl.constexpr,
):
    """dk_j, dv_j of one key from the (query, slot) pairs that chose it, in CSR order.

    Tiles are [BLOCK_P, H_PAD, DH] so that a pair's per-head coefficient broadcasts over the
    head's channels without a per-channel gather.
    """
    D: tl.constexpr = H * DH
    GH: tl.constexpr = G * H
    pid_n = tl.program_id(0)
    pid_b = tl.program_id(1).to(tl.int64)
    key = pid_b * N + pid_n
    start = tl.load(offsets_ptr + key)
    end = tl.load(offsets_ptr + key + 1)
    h = tl.arange(0, H_PAD)
    e = tl.arange(0, DH)
    h_ok = h < H
    hd = h[:, None] * DH + e[None, :]  # [H_PAD, DH] channel index
    dk = tl.zeros((H_PAD, DH), ACC)
    dv = tl.zeros((H_PAD, DH), ACC)
    for p0 in range(start, end, BLOCK_P):
        p = p0 + tl.arange(0, BLOCK_P)
        p_ok = p < end
        pair = tl.load(order_ptr + p, mask=p_ok, other=0)  # flat (b, m, slot) index
        q_row = pair // K  # b * M + m
        c_mask = p_ok[:, None] & h_ok[None, :]  # [BLOCK_P, H_PAD]
        f_mask = c_mask[:, :, None]
        coef_base = coef_ptr + pair[:, None] * (2 * GH) + h[None, :]
        feat_base = q_row[:, None, None] * (G * D) + hd[None, :, :]
        for g in range(G):  # a loop, not unrolled: keeps the live tiles to one group
            ds = tl.load(coef_base + g * H, mask=c_mask, other=0.0)
            a = tl.load(coef_base + GH + g * H, mask=c_mask, other=0.0)
            qg = tl.load(q_ptr + feat_base + g * D, mask=f_mask, other=0.0).to(ACC)
            dzg = tl.load(dz_ptr + feat_base + g * D, mask=f_mask, other=0.0)
            dk += tl.sum(ds[:, :, None] * qg, axis=0)
            dv += tl.sum(a[:, :, None] * dzg, axis=0)
    out = dkv_ptr + key * (2 * D) + hd
    tl.store(out, dk, mask=h_ok[:, None])
    tl.store(out + D, dv, mask=h_ok[:, None])


_bwd_query_jit = triton.jit(_bwd_query_kernel)
_bwd_key_jit = triton.jit(_bwd_key_kernel)
# Tuned per layer shape, never per M or N. The atomic accumulator is re-zeroed around tuning runs.
# Configs from sm_90 resource reports (cuobjdump -res-usage, D=256, H=4, d_rpe=256): every
# variant sits at the register cap; BLOCK_K=16 with 8 warps and 1-2 stages spills least.
_bwd_query_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_K": bk}, num_warps=w, num_stages=st)
             for bk, w, st in ((16, 8, 1), (16, 8, 2), (16, 4, 1), (16, 16, 1), (32, 8, 1))],
    key=["G", "H", "DH", "D_RPE", "KP", "DROPOUT", "DETERMINISTIC", "COMPACT", "DOT_PRECISION", "V_COL"],
    reset_to_zero=["dkv_ptr", "dq_ptr", "dqhat_ptr"],  # all three accumulate with SPLIT
    prune_configs_by={"early_config_prune": prune_tile_configs("q_ptr")},
)(_bwd_query_jit)
_bwd_key_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_P": bp}, num_warps=w) for bp, w in ((16, 4), (32, 4), (32, 8), (64, 8))],
    key=["G", "H", "DH"],
)(_bwd_key_jit)
_bwd_heads_jit = triton.jit(_bwd_heads_kernel)
# Per layer shape and grid class, as the forward's (session 36 on the H100, bf16: intra-map 45 us
# at BLOCK_K = 2 on one warp against 69-256 us for the configs before; the 40- and 64-query
# layers best at (4, 2), (8, 4) or (16, 8)).
_bwd_heads_tuned = triton.autotune(
    configs=[triton.Config({"BLOCK_K": bk}, num_warps=w)
             for bk, w in ((2, 1), (4, 1), (4, 2), (8, 4), (8, 8), (16, 8))],
    key=["H", "DH", "D_RPE", "DROPOUT", "DETERMINISTIC", "SPLIT", "MANY_PROGRAMS"],
    reset_to_zero=["dq_ptr", "dqhat_ptr", "dkv_ptr"],  # dq, dq-hat: accumulators when SPLIT
)(_bwd_heads_jit)
INTERPRETER_HEADS_CONFIG = dict(BLOCK_K=8, num_warps=4)
INTERPRETER_QUERY_CONFIG = dict(BLOCK_K=16, num_warps=4)
INTERPRETER_KEY_CONFIG = dict(BLOCK_P=16, num_warps=4)


# The tensor-core backward (G > 1, or G = 1 without the heads kernel) for fp16 inputs on the GPU;
# False computes that backward with the torch reference (torch_core_backward) instead. Session 24
# turned it off after test_large_offsets' fp16 G = 6 backward gave dq ~5e3 (interpreter: ~16) and
# a NaN on the H200. Session 26 showed on the H200 that fp16 and bf16 alike were wrong at that
# test's d_rpe = 16, in the forward already, and traced it on the CPU (sm_90 TTGIR) to the 16-deep
# dots over the encoding, which attention_fwd.RPE_U_PAD_MIN now pads to 32 (then right on the
# H200, fp16 gradients 4.3e-4 at d_rpe = 16; benchmarks/fwd16_diag.py); at HPTR's shape (d_rpe =
# 256) the fp16 and bf16 G = 6 gradients were right (rel err 5.7e-4 and 4.6e-3 in both layouts,
# atomics and deterministic, BLOCK_K 32 / 8 warps). So on again.
FP16_TENSOR_CORE_BACKWARD = True


def transposed_neighbours(idx, masked, N):
    """CSR of the pairs that chose each key: (order, offsets).

    ``order`` lists flat slot indices (b*M + m)*K + slot grouped by key b*N + j, in ascending
    slot order within a key (stable sort); the pairs of key ``key`` are
    ``order[offsets[key]:offsets[key + 1]]``. Masked and out-of-range slots are left out.
    Deterministic: a stable sort and a binary search, no atomics.
    """
    B = idx.shape[0]
    batch = torch.arange(B, device=idx.device, dtype=torch.int64).view(B, 1, 1) * N
    ok = ~masked & (idx >= 0) & (idx < N)
    key = torch.where(ok, idx.long() + batch, torch.full_like(idx, B * N, dtype=torch.int64)).flatten()
    sorted_key, order = torch.sort(key, stable=True)
    offsets = torch.searchsorted(sorted_key, torch.arange(B * N + 1, device=idx.device, dtype=torch.int64))
    return order.contiguous(), offsets.contiguous()


def attention_core_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept,
                            dz, dsigma, dlse, dkept, *, kv_invalid=None, dropout_p=0.0, seed=0,
                            deterministic=False, shared_kv=False):
    """Gradients (dq_scaled, dqhat, dkv_proj) of the core, in the inputs' dtypes.

    ``shared_kv`` (v33, ``absorbed.py``): kv_proj is [B, N, D], the key tokens as both k and v
    (the forward's ``shared_kv``); the gradient is then dk + dv per token, [B, N, D], in kv's dtype.

    ``masked`` is the selection the forward attended over (bool [B, M, K]); ``kv_invalid`` is
    given only when the forward applied it itself (the fused-KNN path). Upstream gradients may
    be None (zero). ``sigma`` None: ``z`` is z + W^v_h sigma and ``dsigma`` W^v_h^T dz (the
    value product's chain rule, ``KnarpeCoreValue``), so Delta = dz . z + dkept kept - dlse and
    the kernels never read sigma.
    """
    B, M, G, D = q_scaled.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    N = kv_proj.shape[1]
    K = idx.shape[2]
    device = q_scaled.device
    acc = z.dtype
    cdtype = q_scaled.dtype

    def _grad(g, like):
        return torch.zeros_like(like, dtype=acc) if g is None else g.to(acc).contiguous()

    sigma_delta = sigma is not None
    dz, dsigma, dlse, dkept = _grad(dz, z), _grad(dsigma, qhat), _grad(dlse, lse), _grad(dkept, kept)
    if not sigma_delta:
        sigma = z  # never read (SIGMA_DELTA=False)
    # shared key tokens: dk and dv of a token add into one [D] row (atomics), or the key kernel
    # writes both halves of a [2 D] row and they are summed after (deterministic)
    kv_row, v_col = (D, 0) if shared_kv else (2 * D, D)
    dkv_w, dv_col = (D, 0) if shared_kv and not deterministic else (2 * D, D)
    use_heads = G == 1 and _is_pow2(H) and _is_pow2(D // H) and not shared_kv
    may_split = not deterministic and B * M > 0 and (use_heads or GROUP_BACKWARD_SPLITS)
    splits, split_len = heads_backward_splits(B, M, K, device, G) if may_split else (1, max(K, 1))
    flat = None
    if splits > 1:
        # dq, dq-hat and dkv are all fp32 accumulators here: one zeroed buffer, one cast after
        # (dkv, the largest, first: the one ops.distinct_outputs keeps as it is)
        sizes = (B * N * dkv_w, B * M * G * D, B * M * G * H * d_rpe)
        flat = torch.zeros(sum(sizes), dtype=acc, device=device)
        dkv, dq, dqhat = _split_views(flat, sizes, (B, N, dkv_w), (B, M, G, D), (B, M, G, H, d_rpe))
        coef = dkv  # unused
    else:
        dq = _out((B, M, G, D), cdtype, device)
        dqhat = _out((B, M, G, H, d_rpe), cdtype, device)
        if deterministic:
            dkv = _out((B, N, dkv_w), acc, device)
            coef = _out((B, M, K, 2 * G * H), acc, device)
        else:
            dkv = torch.zeros((B, N, dkv_w), dtype=acc, device=device)
            coef = dkv  # unused
    if B > 0 and M > 0:
        geo = torch.float64 if q_pose.dtype == torch.float64 else torch.float32
        f_xy = frequency_table(d_rpe, geo, device)
        has_invalid = kv_invalid is not None
        kvi = kv_invalid.contiguous().view(torch.int8) if has_invalid else f_xy
        # both query kernels take the same pointers and sizes; they read q and q-hat as contiguous
        # (the forward also takes column ranges of one projection: inference only, never here)
        inputs = (q_scaled.contiguous(), qhat.contiguous(), kv_proj.contiguous(),
                  q_pose.detach().to(geo).contiguous(), kv_pose.detach().to(geo).contiguous(),
                  idx, masked.contiguous().view(torch.int8), kvi, f_xy, lse, z, sigma, kept, dz, dsigma, dkept, dlse)
        args = inputs + (dq, dqhat, dkv, coef, M, N, K, float(dropout_p), seed_tensor(seed, device))
        acc_tl = tl.float64 if acc == torch.float64 else tl.float32
        U_PAD, GH_PAD = attention_fwd.rpe_pad(d_rpe), attention_fwd.rows_pad(G, H, cdtype)
        ran_heads = False
        if use_heads:
            many = attention_fwd.many_programs(M * B * splits, device)
            kernel, config = pick_kernel(_bwd_heads_tuned, _bwd_heads_jit, INTERPRETER_HEADS_CONFIG,
                                         attention_fwd.fixed_heads_config(many))

            def launch():
                kernel[(M, B, splits)](
                    *args, split_len=split_len, H=H, DH=D // H, D_RPE=d_rpe,
                    U_PAD=attention_fwd.rpe_pad(d_rpe, dots=False), GH_PAD=GH_PAD, HAS_INVALID=has_invalid,
                    DROPOUT=dropout_p > 0.0, DETERMINISTIC=bool(deterministic), SPLIT=splits > 1, ACC=acc_tl,
                    MANY_PROGRAMS=many, SIGMA_DELTA=sigma_delta, **config)

            ran_heads = attention_fwd.launch_heads_kernel("backward", (H, D // H, d_rpe, cdtype), launch)
        if use_heads and not ran_heads and flat is not None:
            # the heads kernel did not compile (nothing ran): the query kernel writes whole lists
            flat, splits, split_len = None, 1, max(K, 1)
            dq = _out((B, M, G, D), cdtype, device)
            dqhat = _out((B, M, G, H, d_rpe), cdtype, device)
            dkv = torch.zeros((B, N, 2 * D), dtype=acc, device=device)
            args = inputs + (dq, dqhat, dkv, dkv, M, N, K, float(dropout_p), seed_tensor(seed, device))
        if not ran_heads:
            sixteen_bit = cdtype in (torch.bfloat16, torch.float16)
            kernel, config = pick_kernel(_bwd_query_tuned, _bwd_query_jit, INTERPRETER_QUERY_CONFIG,
                                         dict(BLOCK_K=32 if sixteen_bit else 16, num_warps=8, num_stages=1))

            def launch_variant(compact, precision):
                kernel[(M, B, splits)](
                    *args, split_len=split_len, G=G, H=H, DH=D // H, D_PAD=_next_pow2(D), D_RPE=d_rpe, U_PAD=U_PAD,
                    GH_PAD=GH_PAD, G_PAD=max(16, _next_pow2(G)), KP=_next_pow2(K),
                    HAS_INVALID=has_invalid, DROPOUT=dropout_p > 0.0, DETERMINISTIC=bool(deterministic),
                    SPLIT_HI_LO=sixteen_bit, DOT_PRECISION=precision,
                    DOT_UPCAST=attention_fwd.dot_upcast(cdtype), ACC=acc_tl,
                    COMPACT=compact, DOT_CHUNK=attention_fwd.fma_dot_chunk(cdtype, precision, D // H),
                    SPLIT=splits > 1, SIGMA_DELTA=sigma_delta,
                    KV_ROW=kv_row, V_COL=v_col, DKV_ROW=dkv.shape[-1], DV_COL=dv_col,
                    **attention_fwd.tensor_core_config(config, cdtype, precision),
                )

            launch_key = (G, H, D // H, d_rpe, _next_pow2(K), cdtype, has_invalid, dropout_p > 0.0,
                          bool(deterministic), sigma_delta, autotune_on(), device) + \
                ((kv_proj.dtype,) if shared_kv else ()) + attention_fwd.dot_chunk_knobs()
            why_torch = None  # why this call's core backward runs through the torch reference
            if cdtype == torch.float16 and not interpreter_on() and not FP16_TENSOR_CORE_BACKWARD:
                why_torch = RuntimeError("the fp16 tensor-core backward kernel gave wrong gradients on the H200 "
                                         "(session 24, docs/perf-notes.md)")
            else:
                try:
                    attention_fwd.launch_tensor_core("backward", launch_key,
                                                     attention_fwd.backward_variants(G, D, H, cdtype), launch_variant)
                except attention_fwd.NoTensorCoreVariantFits as exc:
                    why_torch = exc
            if why_torch is not None:
                attention_fwd.warn_torch_core("backward", launch_key, why_torch)
                kv_both = torch.cat([kv_proj, kv_proj], -1).to(cdtype) if shared_kv else kv_proj
                dq, dqhat, dkv = torch_core_backward(q_scaled, qhat, kv_both, q_pose, kv_pose, idx, masked, lse, z,
                                                     sigma if sigma_delta else None, kept, dz, dsigma, dlse, dkept,
                                                     kv_invalid=kv_invalid, dropout_p=dropout_p,
                                                     seed=seed, deterministic=deterministic)
                if shared_kv:
                    dkv = (dkv[..., :D].to(acc) + dkv[..., D:].to(acc)).to(kv_proj.dtype)
                return dq, dqhat, dkv
    else:
        dq.zero_()
        dqhat.zero_()
    if deterministic:
        scatter_by_key(q_scaled.contiguous(), dz, coef, idx, masked, dkv, H)  # (the key kernel reads [G, D] rows)
        if shared_kv:
            dkv = dkv[..., :D] + dkv[..., D:]  # (a fixed order: still bitwise reproducible)
    if flat is not None and cdtype != acc:  # the split accumulators: one cast for all three
        dkv, dq, dqhat = _split_views(flat.to(cdtype), sizes, dkv.shape, dq.shape, dqhat.shape)
    return dq, dqhat, dkv.to(kv_proj.dtype)


def _split_views(flat, sizes, *shapes):
    """Consecutive views of ``flat`` with the given element counts and shapes."""
    out, start = [], 0
    for size, shape in zip(sizes, shapes):
        out.append(flat[start:start + size].view(shape))
        start += size
    return out


# Splitting the backward heads kernel's neighbour lists over several programs (as the forward's
# split plan) when B * M programs alone leave the GPU idle: HPTR's 40-light and 64-agent layers
# walk 36-144 neighbours in 40-64 programs on 132 SMs. dq and dq-hat then become fp32 atomic
# accumulators: the same launches (one zero fill, the kernel, one cast), so eager calls split too.
# Never with deterministic=True (the accumulation order of dq would vary). H100, bf16, attention
# dropout 0.1 (session 36, heads_probe): agents-to-all (64 x 144) 100 -> 34 us, lights-to-map
# (40 x 72) 53 -> 30 us; the graphed HPTR training step 10.63 -> 9.69 ms with this alone.
#   None (default): the heuristic below; an int forces that many splits (tests, benchmarks); 1 disables.
BACKWARD_SPLITS: Optional[int] = None
# The G > 1 query kernel (HPTR's anchor decoder) splits its lists by the same rule (v23): 64 agents
# are 64 programs on 132 SMs, and its backward took 380 us of the H200's graphed training step over
# two calls (session 37, v21). On since session 46 timed it against whole lists on an H100 (anchor
# B = 3 graphed step fp32 3.304 -> 2.987 ms, bf16 0.849 -> 0.824); KNARPE_GROUP_BACKWARD_SPLITS=0
# in the environment turns it off for a process and its children.
GROUP_BACKWARD_SPLITS = os.environ.get("KNARPE_GROUP_BACKWARD_SPLITS", "1") != "0"


def heads_backward_splits(B: int, M: int, K: int, device: torch.device, G: int = 1):
    """(splits, slots per split) of the backward's query kernels (the heads kernel; the G > 1
    kernel when GROUP_BACKWARD_SPLITS): the forward's rule for G-row queries
    (attention_fwd.split_plan), in eager calls and captures alike; forced counts
    (BACKWARD_SPLITS) hold on every device, the heuristic only on CUDA (the interpreter splits
    only when forced). Whole lists are (1, K)."""
    forced = BACKWARD_SPLITS if BACKWARD_SPLITS is not None or device.type == "cuda" else 1
    splits, split_len = attention_fwd.split_plan(B, M, K, device, forced, G)
    return (1, max(K, 1)) if splits <= 1 else (splits, split_len)


def scatter_by_key(q_scaled, dz, coef, idx, masked, dkv, H: int) -> None:
    """dkv [B, N, 2D] (written) from the per-pair coefficients coef [B, M, K, 2GH] = [ds, a'] by the
    key-centric kernel over the transposed neighbour lists: no atomics, bitwise reproducible."""
    B, M, G, D = q_scaled.shape
    N, K = dkv.shape[1], idx.shape[2]
    if B > 0 and N > 0:
        order, offsets = transposed_neighbours(idx, masked, N)
        kernel, config = pick_kernel(_bwd_key_tuned, _bwd_key_jit, INTERPRETER_KEY_CONFIG,
                                     dict(BLOCK_P=32, num_warps=4))
        kernel[(N, B)](
            q_scaled, dz, coef, order, offsets, dkv, N, K,
            G=G, H=H, DH=D // H, H_PAD=_next_pow2(H), ACC=tl.float64 if dkv.dtype == torch.float64 else tl.float32,
            **config,
        )


def torch_core_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, dz, dsigma,
                        dlse, dkept, *, kv_invalid=None, dropout_p=0.0, seed=0, deterministic=False):
    """``attention_core_backward`` through the torch reference, for a launch no variant of the
    query kernel fits: the kernels' dropout mask, and with ``deterministic`` the same key-centric
    kernel for dk, dv (the reference's index_add_ uses atomics on CUDA)."""
    B, M, G, D = q_scaled.shape
    H, N, K = qhat.shape[3], kv_proj.shape[1], idx.shape[2]
    device = q_scaled.device
    masked = masked.view(torch.bool)
    if kv_invalid is not None and N > 0:  # the fused-selection forward applied it in the kernel
        in_range = (idx >= 0) & (idx < N)
        chose = torch.gather(kv_invalid, 1, torch.where(in_range, idx, 0).reshape(B, -1)).view_as(idx)
        masked = masked | (chose & in_range)
    keep = None
    if dropout_p > 0.0:
        keep = attention_fwd.dropout_keep_mask(seed_tensor(seed, device), B, M, G, H, K, dropout_p, q_scaled.dtype,
                                               device)
    args = (q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, dz, dsigma, dlse, dkept)
    if not deterministic:
        return reference.attention_core_backward(*args, dropout_p=dropout_p, keep=keep)
    dq, dqhat, ds, a_drop, _, dz_h, _, _ = reference.core_backward_pairs(*args, dropout_p=dropout_p, keep=keep)
    # coef[pair] = [ds (G H), a' (G H)], as the query kernel writes it in deterministic mode
    coef = torch.cat([ds.permute(0, 1, 4, 2, 3).reshape(B, M, K, G * H),
                      a_drop.permute(0, 1, 4, 2, 3).reshape(B, M, K, G * H)], dim=-1).contiguous()
    dkv = torch.zeros((B, N, 2 * D), dtype=ds.dtype, device=device)
    scatter_by_key(q_scaled.contiguous(), dz_h.reshape(B, M, G, D).contiguous(), coef, idx, masked, dkv, H)
    return dq, dqhat, dkv.to(kv_proj.dtype)


def _deterministic_now(deterministic: Optional[bool]) -> bool:
    """A forward's ``deterministic`` at backward time: None follows
    ``torch.are_deterministic_algorithms_enabled()`` then, as eager autograd reads it."""
    return torch.are_deterministic_algorithms_enabled() if deterministic is None else bool(deterministic)


class KnarpeCore(torch.autograd.Function):
    """The attention core with its fused backward.

    forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, k, knn_idx, knn_masked, kv_invalid,
    dist_limit, q_invalid, dropout_p, seed, deterministic) -> (z, sigma, lse, kept, idx, masked)
    as ``attention_core_forward``; knn_idx/knn_masked None selects the neighbours in the kernel.
    Differentiable w.r.t. q_scaled, qhat and kv_proj. Queries marked by q_invalid come out as
    queries with no neighbour (z = sigma = kept = 0, lse = -inf) on both paths, so the backward
    never reads their (possibly NaN) inputs. ``deterministic`` None follows
    ``torch.are_deterministic_algorithms_enabled()`` at backward time. Saves no per-pair
    D-wide tensor: only the inputs, the forward's outputs and the selection.
    """

    @staticmethod
    def forward(ctx, q_scaled, qhat, kv_proj, q_pose, kv_pose, k, knn_idx, knn_masked, kv_invalid, dist_limit,
                q_invalid, dropout_p, seed, deterministic):
        knn = None if knn_idx is None else (knn_idx, knn_masked)
        z, sigma, lse, kept, idx, masked = attention_core_forward(
            q_scaled, qhat, kv_proj, q_pose, kv_pose, k, knn=knn, kv_invalid=kv_invalid, dist_limit=dist_limit,
            q_invalid=q_invalid, dropout_p=dropout_p, seed=seed)
        if knn is None and q_invalid is not None:
            # the fused kernel attends for invalid queries too (their output is dropped later);
            # make them empty so forward and backward agree on the effective selection
            dead = q_invalid[:, :, None, None]
            z.masked_fill_(dead, 0.0)
            sigma.masked_fill_(dead[..., None], 0.0)
            kept.masked_fill_(dead, 0.0)
            lse.masked_fill_(dead, -float("inf"))
        ctx.mark_non_differentiable(idx, masked)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept,
                              kv_invalid if knn is None else None)
        ctx.dropout_p, ctx.seed, ctx.deterministic = float(dropout_p), seed, deterministic  # seed: int or tensor
        return z, sigma, lse, kept, idx, masked

    @staticmethod
    @once_differentiable
    def backward(ctx, dz, dsigma, dlse, dkept, _didx, _dmasked):
        q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, kv_invalid = ctx.saved_tensors
        dq, dqhat, dkv = attention_core_backward(
            q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, dz, dsigma, dlse, dkept,
            kv_invalid=kv_invalid, dropout_p=ctx.dropout_p, seed=ctx.seed,
            deterministic=_deterministic_now(ctx.deterministic))
        need = ctx.needs_input_grad
        return (dq if need[0] else None, dqhat if need[1] else None, dkv if need[2] else None,
                None, None, None, None, None, None, None, None, None, None, None)


class KnarpeCoreValue(torch.autograd.Function):
    """The attention core over a given selection followed by the value product
    y = z + W^v_h sigma_h (``finish_output``'s first step) as one node: eager training's path
    with ``attention_fwd.LAYER_NODE`` off (``attention_layer.KnarpeLayer``, the default, runs the
    same two halves, ``core_value_forward`` and ``core_value_backward``, inside its own node).

    forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, wv, dropout_p, seed,
    deterministic) -> (y [B, M, G, D], lse, kept), wv [H, d_head, d_rpe] in the accumulation dtype.
    Differentiable w.r.t. q_scaled, qhat, kv_proj and wv.

    Why one node: with y saved, the backward's Delta = dz . z + dsigma . sigma + dkept kept
    becomes dy . y + dkept kept (dsigma = W^v_h^T dy), so the kernels need no sigma, and sigma is
    kept only for dW^v = sum_rows dy sigma^T: in 16-bit compute dtypes it is saved rounded to
    that dtype (dW^v's inputs are then as exact as the reference's 16-bit products; Delta's
    precision is untouched). And dsigma is written in sigma's own layout (baddbmm's autograd
    hands it back head-major, which the core then copied). Intra-map B = 3, bf16, one training
    call (benchmarks/layer_memory.py, CPU trace): peak 75.7 -> ~58 MiB.
    """

    @staticmethod
    def forward(ctx, q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, wv, dropout_p, seed, deterministic):
        y, sigma_kept, lse, kept = core_value_forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, wv,
                                                      dropout_p, seed)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, y, sigma_kept, kept, wv)
        ctx.dropout_p, ctx.seed, ctx.deterministic = float(dropout_p), seed, deterministic
        return y, lse, kept

    @staticmethod
    @once_differentiable
    def backward(ctx, dy, dlse, dkept):
        q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, y, sigma, kept, wv = ctx.saved_tensors
        need = ctx.needs_input_grad
        dy = torch.zeros_like(y) if dy is None else dy.to(y.dtype)
        dq, dqhat, dkv, dwv = core_value_backward(
            q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, y, sigma, kept, wv, dy, dlse, dkept,
            need_wv=need[7], need_core=any(need[:3]), dropout_p=ctx.dropout_p, seed=ctx.seed,
            deterministic=ctx.deterministic)
        return (dq if need[0] else None, dqhat if need[1] else None, dkv if need[2] else None,
                None, None, None, None, dwv, None, None, None)


def core_value_forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, wv, dropout_p, seed):
    """The core over a given selection, then y = z + W^v_h sigma_h into z's buffer (wv [H, d_head,
    d_rpe] in the accumulation dtype): (y [B, M, G, D], sigma as the backward keeps it (rounded to
    the compute dtype when that is 16-bit), lse, kept). KnarpeCoreValue's and KnarpeLayer's."""
    z, sigma, lse, kept, _, _ = attention_core_forward(
        q_scaled, qhat, kv_proj, q_pose, kv_pose, idx.shape[2], knn=(idx, masked), dropout_p=dropout_p, seed=seed)
    attention_fwd.value_product(z, sigma, wv, in_place=True)  # y in z's buffer
    sixteen_bit = q_scaled.dtype in (torch.bfloat16, torch.float16)
    return z, (sigma.to(q_scaled.dtype) if sixteen_bit else sigma), lse, kept


def core_value_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, y, sigma, kept, wv, dy, dlse,
                        dkept, *, need_wv: bool, need_core: bool, dropout_p: float, seed, deterministic):
    """(dq_scaled, dqhat, dkv_proj, dW^v) of ``core_value_forward`` for dy [B, M, G, D] in the
    accumulation dtype (None where not needed): dW^v = sum_rows dy sigma^T first (sigma's 16-bit
    copy upcast only for it, gone before the core's buffers exist), then dsigma = W^v_h^T dy written
    in sigma's own layout, and the core's kernels with Delta = dy . y + dkept kept (no sigma read).
    ``deterministic`` as the forward got it (None: the global switch now)."""
    H, DH, d_rpe = wv.shape
    acc = y.dtype
    dy_heads = dy.reshape(-1, H, DH).transpose(0, 1)  # [H, rows, d_head]
    dq = dqhat = dkv = dwv = None
    if need_wv:
        dwv = torch.bmm(dy_heads.transpose(1, 2), sigma.view(-1, H, d_rpe).transpose(0, 1).to(acc))
    if need_core:
        dsigma = torch.empty(sigma.shape, dtype=acc, device=y.device)
        torch.bmm(dy_heads, wv.to(acc), out=dsigma.view(-1, H, d_rpe).transpose(0, 1))
        dq, dqhat, dkv = attention_core_backward(
            q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, y, None, kept, dy, dsigma, dlse, dkept,
            dropout_p=dropout_p, seed=seed, deterministic=_deterministic_now(deterministic))
    return dq, dqhat, dkv, dwv


def knarpe_core(q_scaled, qhat, kv_proj, q_pose, kv_pose, k, *, knn=None, kv_invalid=None, dist_limit=None,
                q_invalid=None, dropout_p=0.0, seed=0, deterministic: Optional[bool] = None):
    """``KnarpeCore.apply`` with ``attention_core_forward``'s keyword arguments."""
    knn_idx, knn_masked = (None, None) if knn is None else knn
    return KnarpeCore.apply(q_scaled, qhat, kv_proj, q_pose, kv_pose, k, knn_idx, knn_masked, kv_invalid,
                            dist_limit, q_invalid, dropout_p, seed, deterministic)
