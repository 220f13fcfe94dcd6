"""The KNARPE operators, registered with ``torch.library`` in the ``knarpe`` namespace.

Registered (schemas as ``torch.ops.knarpe.<name>.default._schema`` prints them):

* ``knarpe::knn_select(Tensor q_pose, Tensor kv_pose, SymInt k, Tensor? kv_invalid,
  Tensor? dist_limit, float? dist_limit_value, Tensor? q_invalid=None) -> (Tensor, Tensor)``
  (idx, masked): the k nearest valid keys (idx int64, masked bool, [B, M, k]); not
  differentiable.
* ``knarpe::attention_core(Tensor q_scaled, Tensor qhat, Tensor kv_proj, Tensor q_pose,
  Tensor kv_pose, Tensor idx, Tensor masked, float dropout_p, Tensor seed, bool? deterministic)
  -> (Tensor, Tensor, Tensor, Tensor)`` (z, sigma, lse, kept): the fused attention core
  (``triton.attention_fwd.attention_core_forward`` over a given selection), differentiable
  w.r.t. q_scaled, qhat and kv_proj through
* ``knarpe::attention_core_backward(...) -> (Tensor, Tensor, Tensor)`` (dq_scaled, dqhat, dkv_proj),
  itself an op, so that AOTAutograd / torch.compile / torch.export see the backward as one node.

Each op has one implementation for every device: CUDA tensors run the Triton kernels; CPU
tensors run them through the Triton interpreter when ``TRITON_INTERPRET=1`` (and triton is
installed), else the gather-based torch reference (``reference.knn_select``,
``reference.attention_core``, ``reference.attention_core_backward``). So an exported program
that carries these ops runs on any device. Fake (meta) implementations give the exact output
shapes and dtypes, so the ops trace with symbolic M and N.

Why ``custom_op`` and not ``triton_op``/``wrap_triton``: ``triton_op`` inspects the kernels at
registration, which would import triton when this package is imported (the package promises
it never does), and it cannot wrap the interpreter's kernels; the ops stay opaque to Inductor
instead, which keeps the hand-tuned launches (autotuning per layer shape) and changes nothing
for CUDA graphs or export.

The dropout seed is a device tensor (int64, one element) read by the kernels through a
pointer: no ``.item()``, and under CUDA-graph replay ``torch.randint`` on the device draws a new
seed per replay. Importing this module touches neither CUDA nor triton.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from . import reference
from .dispatch import interpreter_on, may_keep_tensors, triton_available

NAMESPACE = "knarpe"


def kernels_run_on(t: Tensor) -> bool:
    """Whether an op on tensors like ``t`` runs the Triton kernels (else the torch reference)."""
    if triton_available() is not None:
        return False
    if t.device.type == "cuda":
        return True
    return t.device.type == "cpu" and interpreter_on()


def acc_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype of the core's outputs: fp64 for fp64 inputs, fp32 otherwise."""
    return torch.float64 if dtype == torch.float64 else torch.float32


# ------------------------------------------------------------------------------------------
# knarpe::knn_select
# ------------------------------------------------------------------------------------------
@torch.library.custom_op("knarpe::knn_select", mutates_args=())
def knn_select(q_pose: Tensor, kv_pose: Tensor, k: int, kv_invalid: Optional[Tensor],
               dist_limit: Optional[Tensor], dist_limit_value: Optional[float],
               q_invalid: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    limit = dist_limit if dist_limit is not None else dist_limit_value
    if kernels_run_on(q_pose):
        from .triton.knn import knn_select_triton

        return knn_select_triton(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=limit, q_invalid=q_invalid)
    return reference.knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=limit, q_invalid=q_invalid)


@knn_select.register_fake
def _knn_select_fake(q_pose, kv_pose, k, kv_invalid, dist_limit, dist_limit_value, q_invalid=None):
    B, M = q_pose.shape[0], q_pose.shape[1]
    return (q_pose.new_empty((B, M, k), dtype=torch.int64), q_pose.new_empty((B, M, k), dtype=torch.bool))


# ------------------------------------------------------------------------------------------
# knarpe::attention_core and its backward
# ------------------------------------------------------------------------------------------
def distinct_outputs(outputs: Tuple[Tensor, ...], inputs: Tuple[Optional[Tensor], ...]) -> Tuple[Tensor, ...]:
    """``outputs`` with every tensor that shares memory with an input or with another output, or
    starts inside its storage, cloned: a custom op's returns may not alias its inputs or each
    other (torch.compile refuses the graph otherwise), and its fake implementation promises
    fresh tensors (storage offset 0). The Triton backward returns dq, dq-hat and dkv as views of
    one buffer when its neighbour lists are split (attention_bwd: one zero fill and one cast for
    the three; dkv, the largest, first). Eager callers use the Triton functions directly and
    keep the views."""
    taken = {t.untyped_storage().data_ptr() for t in inputs if isinstance(t, Tensor) and t.numel()}
    result = list(outputs)
    for i in sorted(range(len(result)), key=lambda i: -result[i].numel()):
        t = result[i]
        if not t.numel():
            continue
        where = t.untyped_storage().data_ptr()
        if where in taken or t.storage_offset() != 0:
            result[i] = t.clone(memory_format=torch.contiguous_format)
        else:
            taken.add(where)
    return tuple(result)


@torch.library.custom_op("knarpe::attention_core", mutates_args=())
def attention_core(q_scaled: Tensor, qhat: Tensor, kv_proj: Tensor, q_pose: Tensor, kv_pose: Tensor,
                   idx: Tensor, masked: Tensor, dropout_p: float, seed: Tensor,
                   deterministic: Optional[bool] = None) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    # deterministic only matters for the backward (saved by setup_context)
    if kernels_run_on(q_scaled):
        from .triton.attention_fwd import attention_core_forward

        z, sigma, lse, kept, _, _ = attention_core_forward(
            q_scaled.contiguous(), qhat.contiguous(), kv_proj.contiguous(), q_pose, kv_pose, idx.shape[2],
            knn=(idx, masked), dropout_p=dropout_p, seed=seed)
        return distinct_outputs((z, sigma, lse, kept), (q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, seed))
    return reference.attention_core(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, dropout_p=dropout_p,
                                    seed=seed)


@attention_core.register_fake
def _attention_core_fake(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, dropout_p, seed,
                         deterministic=None):
    B, M, G, D = q_scaled.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    acc = acc_dtype(q_scaled.dtype)
    return (q_scaled.new_empty((B, M, G, D), dtype=acc), q_scaled.new_empty((B, M, G, H, d_rpe), dtype=acc),
            q_scaled.new_empty((B, M, G, H), dtype=acc), q_scaled.new_empty((B, M, G, H), dtype=acc))


@torch.library.custom_op("knarpe::attention_core_backward", mutates_args=())
def attention_core_backward(q_scaled: Tensor, qhat: Tensor, kv_proj: Tensor, q_pose: Tensor, kv_pose: Tensor,
                            idx: Tensor, masked: Tensor, lse: Tensor, z: Tensor, sigma: Tensor, kept: Tensor,
                            dz: Optional[Tensor], dsigma: Optional[Tensor], dlse: Optional[Tensor],
                            dkept: Optional[Tensor], dropout_p: float, seed: Tensor,
                            deterministic: bool) -> Tuple[Tensor, Tensor, Tensor]:
    if kernels_run_on(q_scaled):
        from .triton.attention_bwd import attention_core_backward as triton_backward

        grads = triton_backward(q_scaled.contiguous(), qhat.contiguous(), kv_proj.contiguous(), q_pose, kv_pose,
                                idx.contiguous(), masked, lse.contiguous(), z.contiguous(), sigma.contiguous(),
                                kept.contiguous(), dz, dsigma, dlse, dkept, dropout_p=dropout_p, seed=seed,
                                deterministic=deterministic)
    else:
        grads = reference.attention_core_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z,
                                                  sigma, kept, dz, dsigma, dlse, dkept, dropout_p=dropout_p,
                                                  seed=seed if dropout_p > 0 else None)
    return distinct_outputs(tuple(grads), (q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept,
                                           dz, dsigma, dlse, dkept, seed))


@attention_core_backward.register_fake
def _attention_core_backward_fake(q_scaled, qhat, kv_proj, *args):
    return torch.empty_like(q_scaled), torch.empty_like(qhat), torch.empty_like(kv_proj)


def _setup_context(ctx, inputs, output):
    q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, dropout_p, seed, deterministic = inputs
    z, sigma, lse, kept = output
    ctx.save_for_backward(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, seed, lse, z, sigma, kept)
    ctx.dropout_p, ctx.deterministic = float(dropout_p), deterministic


def _backward(ctx, dz, dsigma, dlse, dkept):
    q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, seed, lse, z, sigma, kept = ctx.saved_tensors
    det = ctx.deterministic
    if det is None:  # read at backward time, as the eager autograd.Function does
        det = torch.are_deterministic_algorithms_enabled()
    dq, dqhat, dkv = torch.ops.knarpe.attention_core_backward(
        q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, dz, dsigma, dlse, dkept,
        ctx.dropout_p, seed, bool(det))
    need = ctx.needs_input_grad
    return (dq if need[0] else None, dqhat if need[1] else None, dkv if need[2] else None,
            None, None, None, None, None, None, None)


attention_core.register_autograd(_backward, setup_context=_setup_context)


# ------------------------------------------------------------------------------------------
# helpers the functional API uses
# ------------------------------------------------------------------------------------------
def dropout_seed(dropout_p: float, device: torch.device) -> Tensor:
    """The seed tensor of one call: drawn on the device (no host sync, graph-safe) with dropout,
    a constant 0 without (the kernels then never read it)."""
    if dropout_p > 0.0:
        return torch.randint(0, 2**31 - 1, (1,), device=device, dtype=torch.int64)
    device = torch.device(device)
    # never written: one per device saves a launch per call; one made before a CUDA-graph
    # capture may be read by it (it is kept alive here), one made during it may not be kept
    if torch.compiler.is_compiling():  # before the dict: reading it would guard the trace on it
        return torch.zeros(1, device=device, dtype=torch.int64)
    seed = _ZERO_SEEDS.get(device)
    if seed is not None:
        return seed
    seed = torch.zeros(1, device=device, dtype=torch.int64)
    if may_keep_tensors(device):
        _ZERO_SEEDS[device] = seed
    return seed


_ZERO_SEEDS = {}


def knn_select_op(q_pose: Tensor, kv_pose: Tensor, k: int, kv_invalid: Optional[Tensor] = None,
                  dist_limit=None, q_invalid: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """``torch.ops.knarpe.knn_select`` with a float-or-tensor ``dist_limit``."""
    if isinstance(dist_limit, Tensor):
        return torch.ops.knarpe.knn_select(q_pose.detach(), kv_pose.detach(), k, kv_invalid, dist_limit, None,
                                           q_invalid)
    return torch.ops.knarpe.knn_select(q_pose.detach(), kv_pose.detach(), k, kv_invalid, None,
                                       None if dist_limit is None else float(dist_limit), q_invalid)


__all__ = ["NAMESPACE", "knn_select", "attention_core", "attention_core_backward", "dropout_seed", "knn_select_op",
           "kernels_run_on"]
