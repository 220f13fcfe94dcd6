"""A KNARPE layer's eager training call as one autograd node (``KnarpeLayer``).

Eager training calls are bound by the host: on the H100 machine (session 40) one training call
of the intra-map layer (bf16, B = 1) took 5.8-7.1 ms of host time for 0.65 ms of GPU kernels, and
a plain aten call costs 10-30 us there, an autograd node's backward much more (10 Linear layers:
0.24 ms forward, 2.2 ms forward + backward). The layer as autograd saw it was ~45 nodes and
~95 launching ops. Here the projections, the attention core, the value product and the output
projection are one node with a hand-written backward, so the autograd engine runs one node
and the backward issues only the GEMMs, reductions and kernels the chain rule needs.

The function is ``finish_output(core(project_inputs(...)))`` of ``attention_fwd`` as autograd
would differentiate it (the same casts to the compute dtype ``cdtype``, the same 16-bit GEMMs);
two differences, both in the last bits: 1/sqrt(d_head) scales the q GEMM's output (addmm's
alpha and beta) rather than the rounded weight, and the weight gradients of W^v and W^k are not
rounded to the compute dtype on their way to the fp32 parameters.

With s = 1/sqrt(d_head), per head h (rows r = (b, m, g); z, sigma, lse, kept from the core):

    q_s = s (x_q W_q^T + b_q),   kv = x_kv W_kv^T + b_kv,   qhat_h = q_s,h W^k_h   (W^k_h: [d_head, d_rpe])
    y_h = z_h + W^v_h sigma_h,   t_h = y_h + b^v_h kept_h,  out = t W_out^T + b_out   (0 where no neighbour)

    backward: dt = dout W_out;  dkept_h = dt_h . b^v_h;  db^v_h = sum_r kept_h dt_h;
              dW^v_h = sum_r dt_h sigma_h^T;  dsigma_h = W^v_h^T dt_h;  (dq_s, dqhat, dkv) = core backward;
              dq_s,h += dqhat_h W^k_h^T;  dW^k_h = sum_r q_s,h^T dqhat_h;  then the projections' GEMMs.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import torch
from torch.autograd.function import once_differentiable

from .. import ops, reference
from . import attention_bwd  # (a module attribute: tests patch what it calls)
from .attention_fwd import no_neighbour_queries

# the published -> internal channel order of the encoding as an index (and its inverse), per
# (d_rpe, device): one gather per weight and call instead of reference.to_internal_rpe_order's
# two concatenations and a stack (whose backward is another concatenation and slices)
_ORDER: Dict[Tuple[int, torch.device], Tuple[torch.Tensor, torch.Tensor]] = {}


def internal_order(d_rpe: int, device: torch.device) -> Tuple[torch.Tensor, torch.Tensor]:
    """(perm, inverse): internal[..., j] = published[..., perm[j]], published = internal[..., inverse]."""
    key = (d_rpe, torch.device(device))
    hit = _ORDER.get(key)
    if hit is None:
        perm = reference.to_internal_rpe_order(torch.arange(d_rpe, dtype=torch.float64)).long()
        hit = _ORDER[key] = (perm.to(device), torch.argsort(perm).to(device))
    return hit


def _output_gemm_input(y, b_v, kept, cdtype) -> torch.Tensor:
    """t = y + b^v_h kept_h in the compute dtype, [rows, D] contiguous (y [B, M, G, D], b_v [H, d_head]
    or None, kept [B, M, G, H]): the output GEMM's input, made by the forward and again by the backward."""
    D = y.shape[-1]
    t = y if b_v is None else torch.addcmul(y.view(-1, *b_v.shape), b_v, kept.view(-1, b_v.shape[0], 1))
    return t.to(cdtype, memory_format=torch.contiguous_format).view(-1, D)


class KnarpeLayer(torch.autograd.Function):
    """forward(q [B, M, G, D], kv [B, N, D], q_pose, kv_pose, idx, masked, q_invalid, in_proj_weight,
    in_proj_bias, out_proj_weight, out_proj_bias, rpe_weight, rpe_bias, n_head, cdtype, dropout_p,
    seed, deterministic) -> out [B, M, G, D] in ``cdtype``; ``masked`` already holds the q_invalid
    rows. Differentiable w.r.t. q, kv and the six weights (biases may be None; rpe_bias's key half
    gets a zero gradient: it adds the same logit to all of a query's neighbours). Double backward
    is not supported."""

    @staticmethod
    def forward(ctx, q, kv, q_pose, kv_pose, idx, masked, q_invalid, in_proj_weight, in_proj_bias, out_proj_weight,
                out_proj_bias, rpe_weight, rpe_bias, n_head, cdtype, dropout_p, seed, deterministic):
        B, M, G, D = q.shape
        N = kv.shape[1]
        H, DH, d_rpe = n_head, D // n_head, rpe_weight.shape[1]
        R = B * M * G
        acc = ops.acc_dtype(cdtype)
        scale = 1.0 / math.sqrt(DH)
        device = q.device
        with torch.autocast(device.type, enabled=False):
            q_c = q.to(cdtype).reshape(R, D)
            kv_c = kv.to(cdtype).reshape(B * N, D)
            w_in = in_proj_weight.to(cdtype)
            if in_proj_bias is not None:
                b_in = in_proj_bias.to(cdtype)
                q_scaled = torch.addmm(b_in[:D], q_c, w_in[:D].t(), beta=scale, alpha=scale)
                kv_proj = torch.addmm(b_in[D:], kv_c, w_in[D:].t())
            else:
                q_scaled = torch.mm(q_c, w_in[:D].t()).mul_(scale)
                kv_proj = torch.mm(kv_c, w_in[D:].t())
            perm, _ = internal_order(d_rpe, device)
            w_rpe = rpe_weight.index_select(1, perm).to(cdtype)  # [2 D, d_rpe], internal order
            w_k = w_rpe[:D].view(H, DH, d_rpe)
            wv = w_rpe[D:].to(acc).view(H, DH, d_rpe)
            # qhat_h = q_s,h W^k_h, written in the kernels' [rows, H, d_rpe] layout through strides
            qhat = torch.empty(R, H, d_rpe, dtype=cdtype, device=device)
            torch.bmm(q_scaled.view(R, H, DH).transpose(0, 1), w_k, out=qhat.transpose(0, 1))
            q_scaled, qhat = q_scaled.view(B, M, G, D), qhat.view(B, M, G, H, d_rpe)
            kv_proj = kv_proj.view(B, N, 2 * D)
            y, sigma, lse, kept = attention_bwd.core_value_forward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx,
                                                                   masked, wv, dropout_p, seed)
            b_v = None if rpe_bias is None else rpe_bias[D:].to(acc).view(H, DH)
            t_c = _output_gemm_input(y, b_v, kept, cdtype)
            w_out = out_proj_weight.to(cdtype)
            if out_proj_bias is not None:
                out = torch.addmm(out_proj_bias.to(cdtype), t_c, w_out.t())
            else:
                out = torch.mm(t_c, w_out.t())
            empty = no_neighbour_queries(lse, q_invalid)
            out = out.view(B, M, G, D).masked_fill_(empty[:, :, None, None], 0.0)
        ctx.set_materialize_grads(False)
        # all through save_for_backward: in-place changes of the inputs are caught, a retained graph
        # (gradcheck, retain_graph=True) can run the backward again, and autograd frees them after
        # the backward otherwise. They all live until this one backward returns, so the output
        # GEMM's input t_c is not kept: the backward recomputes it from y and kept for dW_out and
        # drops it before the core's buffers exist (keeping it: +1.5 MiB at the bf16 intra-map
        # B = 3 peak, +3 MiB in fp32; benchmarks/layer_memory.py)
        ctx.save_for_backward(q_c, kv_c, w_in, w_out, q_pose, kv_pose, idx, masked, q_scaled, qhat, kv_proj, lse, y,
                              sigma, kept, w_k, wv, b_v, empty)
        ctx.sizes = (B, M, G, D, N, H, DH, d_rpe, scale, acc, cdtype)
        ctx.dropout_p, ctx.seed, ctx.deterministic = float(dropout_p), seed, deterministic
        ctx.dtypes = (q.dtype, kv.dtype, in_proj_weight.dtype, None if in_proj_bias is None else in_proj_bias.dtype,
                      out_proj_weight.dtype, rpe_weight.dtype)
        ctx.has_bias = (in_proj_bias is not None, out_proj_bias is not None, rpe_bias is not None)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, dout):
        n_inputs = 18
        if dout is None:
            return (None,) * n_inputs
        (q_c, kv_c, w_in, w_out, q_pose, kv_pose, idx, masked, q_scaled, qhat, kv_proj, lse, y, sigma, kept, w_k, wv,
         b_v, empty) = ctx.saved_tensors
        B, M, G, D, N, H, DH, d_rpe, scale, acc, cdtype = ctx.sizes
        R = B * M * G
        need = ctx.needs_input_grad
        q_dtype, kv_dtype, w_in_dtype, b_in_dtype, w_out_dtype, w_rpe_dtype = ctx.dtypes
        has_in_bias, has_out_bias, has_rpe_bias = ctx.has_bias
        grads = [None] * n_inputs
        with torch.autocast(dout.device.type, enabled=False):
            dout = dout.to(cdtype).masked_fill(empty[:, :, None, None], 0.0).reshape(R, D)
            if need[9]:  # the output GEMM's input, recomputed as the forward made it
                grads[9] = torch.mm(dout.t(), _output_gemm_input(y, b_v, kept, cdtype)).to(w_out_dtype)
            if need[10] and has_out_bias:
                grads[10] = dout.sum(0).to(w_out_dtype)
            dy = torch.mm(dout, w_out).to(acc)  # [R, D]; dt = dy (y and t differ by b^v kept)
            del dout
            dkept = db_v = None
            if b_v is not None:
                dy_heads = dy.view(R, H, DH).transpose(0, 1)  # [H, R, DH]
                dkept = torch.bmm(dy_heads, b_v.unsqueeze(-1)).view(H, R).t().reshape(B, M, G, H)
                if need[12]:
                    db_v = torch.bmm(kept.view(R, H).t().unsqueeze(1), dy_heads).view(D)
                del dy_heads
            dq_s, dqhat, dkv_p, dwv = attention_bwd.core_value_backward(
                q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, y, sigma, kept, wv, dy.view(B, M, G, D),
                None, dkept, need_wv=need[11], need_core=any(need[i] for i in (0, 1, 7, 8, 11)),
                dropout_p=ctx.dropout_p, seed=ctx.seed, deterministic=ctx.deterministic)
            del dy, sigma
            dw_k = None
            if dq_s is not None:
                dqhat_heads = dqhat.view(R, H, d_rpe).transpose(0, 1)  # [H, R, d_rpe]
                if need[11]:
                    dw_k = torch.bmm(q_scaled.view(R, H, DH).transpose(0, 1).transpose(1, 2), dqhat_heads)
                # qhat = q_s W^k: dq_s,h += dqhat_h W^k_h^T, into dq_s's own buffer
                dq_s.view(R, H, DH).transpose(0, 1).baddbmm_(dqhat_heads, w_k.transpose(1, 2))
                del dqhat, dqhat_heads
                # q_s = s (x_q W_q^T + b_q): the scale once, then plain GEMMs
                dq_s = dq_s.view(R, D).mul_(scale)
                dkv_p = dkv_p.view(B * N, 2 * D)
                if need[0]:
                    grads[0] = torch.mm(dq_s, w_in[:D]).view(B, M, G, D).to(q_dtype)
                if need[1]:
                    grads[1] = torch.mm(dkv_p, w_in[D:]).view(B, N, D).to(kv_dtype)
                if need[7]:
                    grads[7] = torch.cat([torch.mm(dq_s.t(), q_c), torch.mm(dkv_p.t(), kv_c)]).to(w_in_dtype)
                if need[8] and has_in_bias:
                    grads[8] = torch.cat([dq_s.sum(0), dkv_p.sum(0)]).to(b_in_dtype)
            if need[11]:
                parts = [torch.zeros(D, d_rpe, dtype=acc, device=w_in.device) if dw_k is None else
                         dw_k.reshape(D, d_rpe).to(acc), dwv.reshape(D, d_rpe)]
                _, inverse = internal_order(d_rpe, w_in.device)
                grads[11] = torch.cat(parts).index_select(1, inverse).to(w_rpe_dtype)
            if need[12] and has_rpe_bias:
                grads[12] = torch.cat([torch.zeros(D, dtype=acc, device=w_in.device), db_v]).to(w_rpe_dtype)
        return tuple(grads)


def knarpe_layer(q4, kv, q_pose, kv_pose, idx, masked, q_invalid, in_proj_weight, in_proj_bias, out_proj_weight,
                 out_proj_bias, rpe_weight, rpe_bias, n_head: int, cdtype: torch.dtype, dropout_p: float, seed,
                 deterministic: Optional[bool]) -> torch.Tensor:
    """``KnarpeLayer.apply`` (poses detached: they get no gradient)."""
    return KnarpeLayer.apply(q4, kv, q_pose.detach(), kv_pose.detach(), idx, masked, q_invalid, in_proj_weight,
                             in_proj_bias, out_proj_weight, out_proj_bias, rpe_weight, rpe_bias, n_head, cdtype,
                             float(dropout_p), seed, deterministic)
