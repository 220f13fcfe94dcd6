"""v33: absorbed key and value projections, for few queries attending to many keys.

The standard path (``attention_fwd.knarpe_attention_triton``) projects every key token once,
kv_proj = x W_kv^T + b_kv, a [B, N, 2D] tensor, then gathers it per neighbour. Where the queries
are few and the keys many (HPTR's traffic lights and agents attending to the map: 40 or 64
queries over ~1024 keys), that projection is most of the call's memory: the enhance-TL layer's
reference peaks at 14.1 MiB in bf16 (session 41), so issue 3's 20x allows 0.7 MiB, and kv_proj
alone is 1 MiB. The same function needs no key projection at all. Per head h (x_j the key
tokens, W_q,h / W_k,h / W_v,h the head's d_head rows of in_proj_weight, s = 1/sqrt(d_head)):

    s q_h . k_jh  = (s W_k,h^T q_h) . x_j + s q_h . b_k,h
    sum_j a_j v_jh = W_v,h (sum_j a_j x_j) + b_v,h sum_j a_j

The logits' second term is one constant per (query, head), which the softmax over j removes. So
the kernel runs on the raw tokens x_j as both keys and values, with each (group, head) pair a
group of its own (G' = G H, one head of width D), query rows

    q'_gh = s W_k,h^T (W_q,h q_g + b_q,h)       (one GEMM with the folded weight s W_k,h^T W_q,h)

and q-hat as before; it returns z'_gh = sum_j a x_j [D], sigma, lse and kept per (g, h), and

    out_g = sum_h [W_o,h W_v,h] z'_gh + [W_o,h W^v_h] sigma_gh + [W_o,h (b_v,h + b^v_h) + b_o / H] kept_gh

(three GEMMs with folded weights; kept is exactly 0 for a query with no neighbour, so such a query
gets exactly 0, as ``finish_output``'s exact-kept case). The call then holds per query
G H (D + d_rpe) values of q' and q-hat and as many of z' and sigma, instead of 2 D per key: it
is taken where 2 M G H <= N. The key tokens are read in place (fp32 under autocast: the kernel
rounds each neighbour's row to the compute dtype as it loads it, as the host cast would) and
never zeroed: the selection excludes padded keys, so no padded row is ever read.

Training calls (autograd recording) take the same path with the projections unfolded, so that
nothing weight-sized is saved: q' = W_k,h^T q_scaled,h and y_h = W_v,h z'_h + W^v_h sigma_h +
(b_v,h + b^v_h) kept_h as batched GEMMs over heads, then the output projection; the core is
``AbsorbedCore``, whose backward is the fused one with ``shared_kv`` (dk + dv of a key token
add into its one row). ``why_not_absorbed`` says why a call does not take the path;
``ABSORBED_KEYS`` (``KNARPE_ABSORBED_KEYS=1``) turns it on: off by default until a GPU run has
timed it (docs/perf-notes.md, "v33").
"""

from __future__ import annotations

import math
import os
from typing import Optional

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from .. import ops, reference
from ..derived import derived, tracked
from ..dispatch import compute_dtype
from ..reference import to_internal_rpe_order
from . import attention_fwd as fwd

ABSORBED_KEYS = os.environ.get("KNARPE_ABSORBED_KEYS", "0") == "1"
# widest D the kernel's [rows, D] tiles take here (HPTR: 256); wider calls keep the standard path
ABSORBED_MAX_WIDTH = 256


def why_not_absorbed(q: torch.Tensor, kv: torch.Tensor, knn, kv_invalid, n_head: int, weights,
                     fuse_selection: bool) -> Optional[str]:
    """None where a call takes the absorbed path, else the reason it does not (one line). ``q``
    the caller's queries ([B, M, D] or [B, M, G, D]), ``weights`` the layer's six."""
    if not ABSORBED_KEYS:
        return "off (ABSORBED_KEYS / KNARPE_ABSORBED_KEYS=1)"
    q4 = q[:, :, None] if q.dim() == 3 else q
    B, M, G, D = q4.shape
    N = kv.shape[1]
    if kv is q:
        return "self-attention (the keys are the queries)"
    if knn is None and fuse_selection:
        return "one-launch selection (FUSE_SELECTION)"
    if not (fwd._eager_plain(q4, kv) and all(w is None or type(w) in (torch.Tensor, torch.nn.Parameter)
                                             for w in weights)):
        return "traced, a tensor subclass, or a device the kernels do not run on"
    if M == 0 or 2 * M * G * n_head > N:
        return f"2 M G H = {2 * M * G * n_head} > N = {N} (the key projection is the smaller tensor)"
    if G * n_head < 2:
        return "G H = 1 (the heads kernel's case)"
    if D > ABSORBED_MAX_WIDTH:
        return f"width {D} > {ABSORBED_MAX_WIDTH} (the kernel's [rows, D] tiles)"
    if knn is not None and kv_invalid is not None:
        return "knn= with kv_invalid (a given selection may point at padding, which must read as zeros)"
    cdtype = compute_dtype(q4)
    if kv.dtype != cdtype and not (kv.dtype == torch.float32 and cdtype in (torch.bfloat16, torch.float16)):
        return f"key tokens in {kv.dtype} for {cdtype} compute"
    return None


def _heads_of(w: torch.Tensor, n_head: int) -> torch.Tensor:
    """Rows [H d_head, ...] of a projection weight as [H, d_head, ...]."""
    return w.view(n_head, w.shape[0] // n_head, *w.shape[1:])


def _acc(t: torch.Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def query_weight(in_proj_weight, n_head):
    """[H D, D]: rows (h, :) of s W_k,h^T W_q,h, so that q' = q W^T + b."""
    D = in_proj_weight.shape[1]
    acc = _acc(in_proj_weight)
    w = in_proj_weight.to(acc)
    w_q = _heads_of(w[:D], n_head) / math.sqrt(D // n_head)  # [H, DH, D]
    w_k = _heads_of(w[D:2 * D], n_head)
    return torch.bmm(w_k.transpose(1, 2), w_q).reshape(-1, D)


def query_bias(in_proj_bias, in_proj_weight, n_head):
    """[H D]: s W_k,h^T b_q,h."""
    D = in_proj_weight.shape[1]
    acc = _acc(in_proj_weight)
    b_q = in_proj_bias[:D].to(acc).view(n_head, 1, D // n_head) / math.sqrt(D // n_head)
    return torch.bmm(b_q, _heads_of(in_proj_weight[D:2 * D].to(acc), n_head)).reshape(-1)


def output_weights(in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias, w_rpe_v, rpe_bias, n_head):
    """(A [D, H D], R [D, H d_rpe], C [D, H]) in the accumulation dtype: column blocks
    W_o,h W_v,h, W_o,h W^v_h (``w_rpe_v`` in the internal channel order) and W_o,h (b_v,h +
    b^v_h) (+ b_o / H where ``out_proj_bias`` is given)."""
    D = in_proj_weight.shape[1]
    H = n_head
    acc = _acc(out_proj_weight)
    w_o = out_proj_weight.to(acc).view(D, H, D // H).transpose(0, 1)  # [H, D_out, DH]
    a = torch.bmm(w_o, _heads_of(in_proj_weight[2 * D:].to(acc), H))  # [H, D_out, D]
    r = torch.bmm(w_o, _heads_of(w_rpe_v.to(acc), H))  # [H, D_out, d_rpe]
    b_v = torch.zeros(D, dtype=acc, device=out_proj_weight.device)
    if in_proj_bias is not None:
        b_v = b_v + in_proj_bias[2 * D:].to(acc)
    if rpe_bias is not None:
        b_v = b_v + rpe_bias[D:].to(acc)
    c = torch.bmm(w_o, b_v.view(H, D // H, 1))[..., 0].transpose(0, 1)  # [D_out, H]
    if out_proj_bias is not None:
        c = c + out_proj_bias.to(acc)[:, None] / H
    return a.transpose(0, 1).reshape(D, -1), r.transpose(0, 1).reshape(D, -1), c


class AbsorbedCore(torch.autograd.Function):
    """The core on shared key tokens: forward(q' [B, M, G', D], q-hat [B, M, G', 1, d_rpe], kv [B, N,
    D], poses, idx, masked, dropout_p, seed, deterministic) -> (z', sigma, lse, kept), differentiable
    w.r.t. q', q-hat and kv (dk + dv per token, in kv's dtype). Saves the inputs and outputs only,
    as ``attention_bwd.KnarpeCore``; ``deterministic`` None follows the global switch at backward
    time."""

    @staticmethod
    def forward(ctx, q_abs, qhat, kv, q_pose, kv_pose, idx, masked, dropout_p, seed, deterministic):
        z, sigma, lse, kept, _, _ = fwd.attention_core_forward(
            q_abs, qhat, kv, q_pose, kv_pose, idx.shape[2], knn=(idx, masked), dropout_p=dropout_p, seed=seed,
            shared_kv=True)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(q_abs, qhat, kv, q_pose, kv_pose, idx, masked, lse, z, sigma, kept)
        ctx.dropout_p, ctx.seed, ctx.deterministic = float(dropout_p), seed, deterministic
        return z, sigma, lse, kept

    @staticmethod
    @once_differentiable
    def backward(ctx, dz, dsigma, dlse, dkept):
        from .attention_bwd import _deterministic_now, attention_core_backward

        q_abs, qhat, kv, q_pose, kv_pose, idx, masked, lse, z, sigma, kept = ctx.saved_tensors
        dq, dqhat, dkv = attention_core_backward(
            q_abs, qhat, kv, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, dz, dsigma, dlse, dkept,
            dropout_p=ctx.dropout_p, seed=ctx.seed, deterministic=_deterministic_now(ctx.deterministic),
            shared_kv=True)
        need = ctx.needs_input_grad
        return (dq if need[0] else None, dqhat if need[1] else None, dkv if need[2] else None,
                None, None, None, None, None, None, None)


def _training_layer(q_c, kv, q_pose, kv_pose, idx, masked, q_invalid, in_proj_weight, in_proj_bias,
                    out_proj_weight, out_proj_bias, rpe_weight, rpe_bias, H, cdtype, dropout_p, deterministic):
    """A training call's layer (autograd records it): the projections unfolded (the module
    docstring), so that autograd saves activations of the few queries and casts of the weights,
    nothing of the keys' size beyond the caller's key tokens themselves."""
    B, M, G, D = q_c.shape
    DH, d_rpe, rows = D // H, rpe_weight.shape[1], B * M * G
    scale = 1.0 / math.sqrt(DH)

    def q_scaled_then_kv(i, rows):  # as project_inputs: 1/sqrt(d_head) folded into the q rows, one rounding
        return ((rows * scale) if i == 0 else rows).to(cdtype)

    tag = ("q_scaled, kv", cdtype)
    w_q, w_kv = fwd.derived_rows(in_proj_weight, tag, [D, 2 * D], q_scaled_then_kv)
    w_k, w_v = w_kv.split(D)
    b_q = None if in_proj_bias is None else fwd.derived_rows(in_proj_bias, tag, [D, 2 * D], q_scaled_then_kv)[0]
    q_scaled = F.linear(q_c, w_q, b_q)
    q_heads = q_scaled.view(rows, H, DH).transpose(0, 1)  # [H, rows, DH]
    q_abs = torch.bmm(q_heads, w_k.view(H, DH, D)).transpose(0, 1).reshape(B, M, G * H, D).contiguous()
    w_rpe_k, w_rpe_v = fwd.derived_rows(rpe_weight, ("internal", cdtype), [D, D], lambda i, rows: rows,
                                        rowwise=lambda w: to_internal_rpe_order(w).to(cdtype))
    qhat = torch.bmm(q_heads, w_rpe_k.view(H, DH, d_rpe)).transpose(0, 1).reshape(B, M, G * H, 1, d_rpe).contiguous()
    z, sigma, lse, kept = AbsorbedCore.apply(q_abs, qhat, kv, q_pose.detach(), kv_pose.detach(), idx, masked,
                                             dropout_p, ops.dropout_seed(dropout_p, kv.device), deterministic)
    # y_h = W_v,h z'_h + W^v_h sigma_h + (b_v,h + b^v_h) kept_h: [H, rows, DH]
    y = torch.bmm(z.view(rows, H, D).transpose(0, 1).to(cdtype), w_v.view(H, DH, D).transpose(1, 2))
    y = torch.baddbmm(y, sigma.view(rows, H, d_rpe).transpose(0, 1).to(cdtype),
                      w_rpe_v.view(H, DH, d_rpe).transpose(1, 2))
    b_v = None if in_proj_bias is None else in_proj_bias[2 * D:]
    if rpe_bias is not None:
        b_v = rpe_bias[D:] if b_v is None else b_v + rpe_bias[D:]
    if b_v is not None:
        y = torch.addcmul(y, b_v.to(cdtype).view(H, 1, DH), kept.view(rows, H).transpose(0, 1)[..., None].to(cdtype))
    out = F.linear(y.transpose(0, 1).reshape(B, M, G, D), out_proj_weight.to(cdtype),
                   None if out_proj_bias is None else out_proj_bias.to(cdtype))
    return out.masked_fill(fwd.no_neighbour_queries(lse, q_invalid)[:, :, None, None], 0.0)


def absorbed_attention(q4, kv, q_pose, kv_pose, k, in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias,
                       rpe_weight, rpe_bias, *, n_head, kv_invalid, q_invalid, dist_limit, knn, dropout_p, cast_to,
                       deterministic=None):
    """The layer on the absorbed path (the module docstring's formulas): (out [B, M, G, D], (idx,
    masked)). ``q4`` is the caller's [B, M, G, D] queries (zeroed and cast here), ``kv`` the
    caller's key tokens, read in place. Checked by ``why_not_absorbed`` first."""
    B, M, G, D = q4.shape
    H = n_head
    d_rpe = rpe_weight.shape[1]
    cdtype = cast_to or compute_dtype(q4)
    q4, _ = reference.zero_padding(q4, q4, q_invalid, q_invalid, cast_to)  # (the queries alone)
    idx, masked = fwd._call_selection(fwd.knn_select_triton, q_pose, kv_pose, k, knn, kv_invalid, dist_limit,
                                      q_invalid)
    if tracked(q4, kv, in_proj_weight, in_proj_bias, out_proj_weight, out_proj_bias, rpe_weight, rpe_bias):
        with torch.autocast(q4.device.type, enabled=False):
            out = _training_layer(q4.to(cdtype), kv, q_pose, kv_pose, idx, masked, q_invalid, in_proj_weight,
                                  in_proj_bias, out_proj_weight, out_proj_bias, rpe_weight, rpe_bias, H, cdtype,
                                  dropout_p, deterministic)
        return out, (idx, masked)
    with torch.autocast(q4.device.type, enabled=False):
        q_c = q4.to(cdtype)
        w_abs = derived(in_proj_weight, ("absorbed q", cdtype), lambda: query_weight(in_proj_weight, H).to(cdtype))
        b_abs = None
        if in_proj_bias is not None:
            b_abs = derived(in_proj_bias, ("absorbed q", cdtype),
                            lambda: query_bias(in_proj_bias, in_proj_weight, H).to(cdtype), also=(in_proj_weight,))
        q_abs = F.linear(q_c, w_abs, b_abs).view(B, M, G * H, D)  # contiguous: rows (g, h) of width D
        # q-hat_gh = W^k_h^T q_scaled,gh from q directly, as project_inputs folds it for 16-bit inference
        w_hat = derived(in_proj_weight, ("qhat", cdtype),
                        lambda: fwd._qhat_weight(in_proj_weight, rpe_weight, H, 1.0 / math.sqrt(D // H)).to(cdtype),
                        also=(rpe_weight,))
        b_hat = None
        if in_proj_bias is not None:
            b_hat = derived(in_proj_bias, ("qhat", cdtype),
                            lambda: fwd._qhat_bias(in_proj_bias, rpe_weight, H, 1.0 / math.sqrt(D // H)).to(cdtype),
                            also=(rpe_weight,))
        qhat = F.linear(q_c, w_hat, b_hat).view(B, M, G * H, 1, d_rpe)
        del q_c, q4
        seed = ops.dropout_seed(dropout_p, kv.device)
        z, sigma, lse, kept, _, _ = fwd.attention_core_forward(
            q_abs, qhat, kv, q_pose, kv_pose, idx.shape[2], knn=(idx, masked), dropout_p=dropout_p, seed=seed,
            shared_kv=True)
        del q_abs, qhat
        w_rpe_v = rpe_weight[D:]  # published channel order; the kernels' sigma is in the internal one

        # without dropout kept is 1 (to rounding) for a query with a neighbour and exactly 0 for one
        # without, so b_o rides on it and such a query gets exactly 0 with no mask (finish_output's
        # exact-kept case); under dropout kept is the kept weights' sum: b_o is added, the rows masked
        exact_kept = dropout_p == 0.0
        b_o = out_proj_bias if exact_kept else None

        def make_weights():
            a, r, c = output_weights(in_proj_weight, in_proj_bias, out_proj_weight, b_o,
                                     to_internal_rpe_order(w_rpe_v.to(_acc(w_rpe_v))), rpe_bias, H)
            return torch.cat([a, r, c], 1).to(cdtype)  # [D, H D | H d_rpe | H]

        w_out = derived(out_proj_weight, ("absorbed out", cdtype, exact_kept), make_weights,
                        also=(in_proj_weight, rpe_weight, in_proj_bias, out_proj_bias, rpe_bias))
        rows = B * M * G
        out = F.linear(z.view(rows, H * D).to(cdtype), w_out[:, :H * D])
        del z
        out.addmm_(sigma.view(rows, H * d_rpe).to(cdtype), w_out[:, H * D:H * (D + d_rpe)].t())
        out.addmm_(kept.view(rows, H).to(cdtype), w_out[:, H * (D + d_rpe):].t())
        out = out.view(B, M, G, D)
        if not exact_kept:
            if out_proj_bias is not None:
                out += out_proj_bias.to(cdtype)
            out = out.masked_fill(fwd.no_neighbour_queries(lse, q_invalid)[:, :, None, None], 0.0)
    return out, (idx, masked)
