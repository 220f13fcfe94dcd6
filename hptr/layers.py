"""The building blocks of HPTR: MLPs, PointNet polyline encoders and the pre-LN transformer layer.

Every block reproduces the function of its published counterpart (zhejz/HPTR, ``src/models/
modules/``) in eval mode; the names here are ours, and ``hptr.published`` maps the published
state-dict names onto them.

The transformer layer (:class:`TransformerLayer`) is the published ``TransformerCrossAttention``
with ``norm_first=True``, written as three residual steps::

    x = x + SelfAttn(self_norm(x) -> self_norm(x))              (optional: "knarpe" or "full")
    x = x + CrossAttn(query_norm(x) -> context_norm(context))   (KNARPE)
    x = x + FF(ff.norm(x))
    x = 0 where the query token is padding                      (when ``x_invalid`` is given)

Note the two separate layer norms of the attention step: even when the context is the query set
itself (the intra-map encoder), queries go through ``query_norm`` and keys/values through
``context_norm``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from typing import Iterator, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from knarpe_kernels import KnarpeAttention
from knarpe_kernels.derived import derived, tracked
from knarpe_kernels.graphed import cut_into_views

Knn = Tuple[Tensor, Tensor]

SELF_ATTENTION_KINDS = (None, "knarpe", "full")


def linear(x: Tensor, weight: Tensor, bias: Optional[Tensor] = None) -> Tensor:
    """``F.linear``; under autocast, in inference, with the weight and bias cast once.

    Autocast casts an fp32 weight to its dtype on every call unless its cast cache holds it, and
    that cache lives only as long as the outermost autocast context and is off in a CUDA-graph
    capture (``hptr.graphs``: cached casts would be freed under the graph). Here the cast copies
    are weight-derived tensors (:mod:`knarpe_kernels.derived`): kept while the weight is
    unchanged, recomputed after an in-place update, pinned and refreshed in a capture. Same
    values as autocast's casts, so the same outputs; ~60 launches fewer per bf16 streaming step.
    The copies stay while the weights live (half their fp32 size in bf16; HPTR: ~30 MB);
    ``knarpe_kernels.derived.clear_cache()`` frees them. Training (autograd tracks the weight)
    and tracing keep autocast's own casts.
    """
    cast = _inference_casts(weight, bias, x)
    if cast is None:
        cast = _training_casts(weight, bias, x)
    if cast is not None:
        weight, bias = cast
    return F.linear(x, weight, bias)


# Training under autocast: one batched cast of the model's linear weights per forward (v32). A
# CUDA-graph capture runs autocast without its cast cache, so every linear call cast its fp32
# weight and bias (a kernel each) and their backward cast the gradients back (one more each):
# ~480 tiny kernels of HPTR's graphed training step. :func:`batched_training_casts` casts them all
# as one ``torch.cat`` (fp32) and one cast to bf16, and the gradients back the same way.
# On by default since session 48 (H200, WOMD model, 64 agents, graphed training step, bf16: triton
# 8.418 -> 8.204 ms, reference 16.679 -> 16.475; fp32 unchanged, it casts nothing). Its buffers are
# weight-sized (the 8.5 M parameters cast: 17 MB bf16, 34 MB fp32), not activation-sized.
# HPTR_BATCHED_TRAINING_CASTS=0 in the environment turns it off for a process and its children
# (A/B runs of benchmarks/bench_hptr.py, whose items run in child processes).
BATCHED_TRAINING_CASTS = os.environ.get("HPTR_BATCHED_TRAINING_CASTS", "1") != "0"
_TRAINING_CASTS = threading.local()  # .casts: {id(param): (param, its cast)} while a forward runs


class _BatchedCast(torch.autograd.Function):
    """``tensors`` cast to ``dtype``, as views of one buffer (one ``torch.cat``, one cast); the
    backward concatenates the casts' gradients the same way, casts them back and returns views
    (None where a cast got no gradient: an unused weight keeps ``.grad`` None, as with
    autocast's own casts). Both casts round as ``Tensor.to`` does: the same values."""

    @staticmethod
    def forward(ctx, dtype: torch.dtype, *tensors: Tensor):
        ctx.shapes = [t.shape for t in tensors]
        ctx.source_dtype = tensors[0].dtype
        # cat in the tensors' own dtype, then one cast: a cat into an output of another dtype
        # copies input by input (a kernel each: session 46's H100 step got slower with it)
        flat = torch.cat([t.reshape(-1) for t in tensors]).to(dtype)
        return tuple(_cut(flat, ctx.shapes))

    @staticmethod
    def backward(ctx, *grads: Optional[Tensor]):
        present = [i for i, g in enumerate(grads) if g is not None]
        out: List[Optional[Tensor]] = [None] * len(grads)
        if present:
            shapes = [ctx.shapes[i] for i in present]
            flat = torch.cat([grads[i].reshape(-1) for i in present]).to(ctx.source_dtype)
            for i, g in zip(present, _cut(flat, shapes)):
                out[i] = g
        return (None, *out)


def _cut(flat: Tensor, shapes: Sequence[torch.Size]) -> List[Tensor]:
    """``flat`` cut into consecutive views of ``shapes``."""
    return cut_into_views(flat, _shape_templates(tuple(shapes)))


@functools.lru_cache(maxsize=16)
def _shape_templates(shapes: Tuple[torch.Size, ...]) -> List[Tensor]:
    """Meta tensors of ``shapes`` (no memory), made once per model layout: ~90 per forward
    otherwise, a few us of host each."""
    return [torch.empty(s, device="meta") for s in shapes]


def batched_cast_parameters(model: nn.Module) -> List[Tensor]:
    """The parameters :func:`linear` and :func:`_compute_weights` read, in module order: the
    weights and biases of our :class:`Linear` layers and of :class:`FullSelfAttention`'s
    projections. Not the KNARPE layers' (they fold scales in fp32 and round once), nor the layer
    norms' (autocast runs layer_norm in fp32), nor the anchors' embedding (an einsum's operand)."""
    params, seen = [], set()
    for module in model.modules():
        if type(module) is Linear:
            own = (module.weight, module.bias)
        elif type(module) is FullSelfAttention:
            own = (module.in_proj_weight, module.in_proj_bias, module.out_proj_weight, module.out_proj_bias)
        else:
            continue
        for p in own:
            if p is not None and id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    return params


@contextlib.contextmanager
def batched_training_casts(model: nn.Module, device: torch.device) -> Iterator[None]:
    """While a training forward of ``model`` runs under autocast on ``device``: every fp32
    parameter of :func:`batched_cast_parameters` that autograd tracks is cast once, all in one
    batched cast, and :func:`linear` uses those casts instead of casting at every call. A no-op
    outside autocast, without grad, under torch.compile (inductor fuses the casts itself), inside
    another such block, or with :data:`BATCHED_TRAINING_CASTS` off."""
    kind = device.type
    # is_compiling first: under torch.compile nothing here is traced (not the thread-local either)
    if (torch.compiler.is_compiling() or not BATCHED_TRAINING_CASTS or not torch.is_autocast_enabled(kind)
            or not torch.is_grad_enabled() or getattr(_TRAINING_CASTS, "casts", None) is not None):
        yield
        return
    dtype = torch.get_autocast_dtype(kind)
    params = [p for p in batched_cast_parameters(model)
              if p.requires_grad and p.dtype == torch.float32 and p.device == device]
    if not params:
        yield
        return
    casts = _BatchedCast.apply(dtype, *params)
    _TRAINING_CASTS.casts = {id(p): (p, c) for p, c in zip(params, casts)}
    _TRAINING_CASTS.dtype, _TRAINING_CASTS.used = dtype, set()
    try:
        yield
    finally:
        _TRAINING_CASTS.casts = None


def _training_casts(weight: Tensor, bias: Optional[Tensor], x: Tensor) -> Optional[Tuple[Tensor, Optional[Tensor]]]:
    """(weight, bias) from the running :func:`batched_training_casts` block, where it cast them
    and autocast would cast for ``x`` to its dtype; None elsewhere. A weight read a second time in
    one forward takes autocast's own cast there, so its gradients still add in fp32, as they
    would with autocast's casts alone."""
    if torch.compiler.is_compiling():  # (batched_training_casts never runs there)
        return None
    casts = getattr(_TRAINING_CASTS, "casts", None)
    if casts is None:
        return None
    entry = casts.get(id(weight))
    device = x.device.type
    if (entry is None or entry[0] is not weight or id(weight) in _TRAINING_CASTS.used
            or not torch.is_autocast_enabled(device) or torch.get_autocast_dtype(device) != _TRAINING_CASTS.dtype):
        return None
    if bias is not None:
        bias_entry = casts.get(id(bias))
        if bias_entry is None or bias_entry[0] is not bias or id(bias) in _TRAINING_CASTS.used:
            return None
        _TRAINING_CASTS.used.add(id(bias))
        bias = bias_entry[1]
    _TRAINING_CASTS.used.add(id(weight))
    return entry[1], bias


def _inference_casts(weight: Tensor, bias: Optional[Tensor], x: Tensor) -> Optional[Tuple[Tensor, Optional[Tensor]]]:
    """(weight, bias) cast once to autocast's dtype (weight-derived tensors, :func:`linear`) where
    autocast would cast the fp32 weight for ``x``'s device, autograd does not record it and no
    compiler traces; None elsewhere."""
    device = x.device.type
    if (not torch.is_autocast_enabled(device) or weight.dtype != torch.float32 or tracked(weight, bias)
            or torch.compiler.is_compiling()):
        return None
    dtype = torch.get_autocast_dtype(device)
    return _cast_once(weight, dtype), _cast_once(bias, dtype)


def linear_relu(layer: nn.Module, x: Tensor) -> Tensor:
    """``relu(layer(x))`` for a :class:`Linear` ``layer``; in inference, with a bias and no hooks,
    one GEMM with the ReLU in its epilogue (``torch._addmm_activation``: cuBLASLt's bias + ReLU
    epilogue on CUDA, where its conditions hold; otherwise the same GEMM then an in-place ReLU)
    instead of a GEMM and a ReLU launch: 15 launches fewer per streaming step of the WOMD model.
    Weights cast as :func:`linear` casts them, the input as autocast would; same values."""
    weight, bias = layer.weight, layer.bias
    device = x.device.type
    if (type(layer) is not Linear or bias is None or layer._forward_hooks or layer._forward_pre_hooks
            or tracked(x, weight, bias) or torch.compiler.is_compiling() or x.dim() < 2):
        return F.relu(layer(x))
    cast = _inference_casts(weight, bias, x)
    if cast is not None:
        weight, bias = cast
        if x.is_floating_point() and x.dtype != weight.dtype:
            x = x.to(weight.dtype)
    if x.dtype != weight.dtype or bias.dtype != weight.dtype or not _lt_epilogue_shape(x, weight):
        return F.relu(layer(x))
    with torch.autocast(device, enabled=False):
        out = torch._addmm_activation(bias, x.reshape(-1, x.shape[-1]), weight.t())
    return out.view(*x.shape[:-1], weight.shape[0])


def _lt_epilogue_shape(x: Tensor, weight: Tensor) -> bool:
    """Whether ``x @ weight.T`` is a GEMM cuBLASLt's bias + ReLU epilogue is asked to run: a
    contiguous input and 16-byte rows on both sides (features a multiple of 8 in 16-bit, of 4 in
    fp32). Other shapes (the WOMD inputs' 29, 38 or 5 attributes) keep the plain GEMM and ReLU,
    the path every shape took before, rather than rely on the library's own fallbacks."""
    per_row = 16 // x.element_size()
    return (x.is_contiguous() and x.shape[-1] % per_row == 0 and weight.shape[0] % per_row == 0
            and x.numel() > 0)


def _cast_once(param: Optional[Tensor], dtype: torch.dtype) -> Optional[Tensor]:
    """``param.to(dtype)``, kept as a weight-derived tensor (None stays None)."""
    return None if param is None else derived(param, ("autocast", dtype), lambda: param.to(dtype))


class Linear(nn.Linear):
    """``nn.Linear`` (same parameters and state-dict names) whose forward is :func:`linear`."""

    def forward(self, x: Tensor) -> Tensor:
        return linear(x, self.weight, self.bias)


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` (same parameters and state-dict names); under autocast, in inference, a
    16-bit input is normalised in its own dtype.

    CUDA autocast runs layer_norm in fp32: a bf16 input is cast up, and the fp32 output is cast
    back down by every consumer here (the Linear layers and KNARPE calls compute in bf16), two
    launches around each norm (52 per bf16 streaming step of the WOMD model, perf-notes v9d).
    The 16-bit kernel accumulates in fp32 too; only gamma and beta are rounded to the input
    dtype (cast once, as weight-derived tensors: see :func:`linear`), which moves the output by
    about one bf16 rounding.
    Training and tracing keep autocast's fp32 norm.
    """

    def forward(self, x: Tensor) -> Tensor:
        device = x.device.type
        weight, bias = self.weight, self.bias
        if self._own_dtype(x):
            weight, bias = _cast_once(weight, x.dtype), _cast_once(bias, x.dtype)
            with torch.autocast(device, enabled=False):
                return F.layer_norm(x, self.normalized_shape, weight, bias, self.eps)
        return F.layer_norm(x, self.normalized_shape, weight, bias, self.eps)

    def _own_dtype(self, x: Tensor) -> bool:
        """Whether ``x`` is normalised in its own 16-bit dtype (autocast, inference, no trace)."""
        device = x.device.type
        return (torch.is_autocast_enabled(device) and x.dtype == torch.get_autocast_dtype(device)
                and x.dtype in (torch.bfloat16, torch.float16) and not tracked(x, self.weight, self.bias)
                and not torch.compiler.is_compiling())


FUSED_ADD_NORM = True  # add_then_norm's one-launch path where it applies (off: the two torch ops)


def add_then_norm(x: Tensor, a: Tensor, norm: nn.Module, fused: bool = True) -> Tuple[Tensor, Tensor]:
    """``(t, norm(t))`` with ``t = x + a``: the residual step of a pre-LN layer and the norm of the
    next. With ``fused`` (the layer runs the Triton KNARPE backend), in inference, where the
    Triton kernels run (CUDA, or the interpreter), one launch writes both
    (``knarpe_kernels.triton.add_norm``): 12 launches fewer per streaming step of the WOMD model.
    The same values up to the variance's summation order."""
    if fused and FUSED_ADD_NORM and _add_norm_applies(x, a, norm):
        from knarpe_kernels.triton.add_norm import add_layer_norm

        weight, bias = norm.weight, norm.bias
        if norm._own_dtype(x):
            weight, bias = _cast_once(weight, x.dtype), _cast_once(bias, x.dtype)
        return add_layer_norm(x, a, weight, bias, norm.eps)
    t = x + a
    return t, norm(t)


def _add_norm_applies(x: Tensor, a: Tensor, norm: nn.Module) -> bool:
    from knarpe_kernels import ops

    if type(norm) is not LayerNorm or norm._forward_hooks or norm._forward_pre_hooks:
        return False
    if not (x.shape == a.shape and x.dtype == a.dtype and x.device == a.device and x.is_contiguous()
            and a.is_contiguous() and x.is_floating_point() and tuple(norm.normalized_shape) == (x.shape[-1],)):
        return False
    if torch.compiler.is_compiling() or tracked(x, a, norm.weight, norm.bias) or not ops.kernels_run_on(x):
        return False
    from knarpe_kernels.triton.add_norm import MAX_D  # triton is there (kernels_run_on)

    if not 0 < x.shape[-1] <= MAX_D:
        return False
    # the norm's output dtype must be x's: its own 16-bit path, or parameters of x's dtype
    return norm._own_dtype(x) or all(p is None or p.dtype == x.dtype for p in (norm.weight, norm.bias))


class MLP(nn.Module):
    """Linear layers with ReLU in between; optionally a ReLU after the last one.

    ``valid`` (bool, broadcastable to the output without its last dim) zeroes padding rows
    before the final ReLU, as the published ``MLP.forward`` does with its ``valid_mask``;
    ``invalid``, its complement, does the same where the caller has it (no launch to negate).
    """

    def __init__(self, dims: Sequence[int], final_relu: bool = True) -> None:
        super().__init__()
        if len(dims) < 2:
            raise ValueError(f"an MLP needs at least an input and an output size, got dims={list(dims)}")
        self.linears = nn.ModuleList(Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.final_relu = final_relu

    def forward(self, x: Tensor, valid: Optional[Tensor] = None, *, invalid: Optional[Tensor] = None) -> Tensor:
        if valid is not None and invalid is not None:
            raise ValueError("MLP takes valid or invalid, not both")
        if valid is not None:
            invalid = ~valid
        linears = self.linears
        for i in range(len(linears) - 1):
            x = linear_relu(linears[i], x)
        layer = linears[-1]
        if invalid is not None and self.final_relu:
            return masked_relu(layer, x, invalid)
        x = linear_relu(layer, x) if self.final_relu else layer(x)
        return x if invalid is None else x.masked_fill(invalid[..., None], 0.0)


def masked_relu(layer: nn.Module, x: Tensor, invalid: Tensor) -> Tensor:
    """``relu(layer(x))`` with the rows where ``invalid`` (bool, the output's shape without its
    last dim) set to 0. relu(masked_fill(y, 0)) = masked_fill(relu(y), 0), gradients included, so
    the order is free. In inference the ReLU rides on the GEMM (:func:`linear_relu`), then the mask.
    With autograd, mask first and ReLU in place: autograd then keeps one tensor, the ReLU's output
    (the mask's backward needs only the mask), instead of the ReLU's output and the masked copy,
    which the next layer saves as its input. For the WOMD map encoder in bf16 (1024 polylines x 20
    nodes) that is 10 MiB less per masked node-feature tensor of 256 channels, 5 MiB per 128."""
    if tracked(x, layer.weight, layer.bias) or torch.compiler.is_compiling():
        return F.relu(layer(x).masked_fill(invalid[..., None], 0.0), inplace=True)
    return linear_relu(layer, x).masked_fill(invalid[..., None], 0.0)


class PointNet(nn.Module):
    """VectorNet-style polyline encoder: node MLP, then stages of (linear, ReLU, max-pool, concat).

    Input ``x [B, P, L, C]`` (P polylines of L nodes), ``valid [B, P, L]``. Each stage maps the
    node features to hidden/2 channels, sets padding nodes to 0 and concatenates every node's
    features with the polyline's max over its nodes. The final pooling takes the max over the
    valid nodes only. Returns ``(emb [B, P, hidden], token_valid [B, P])`` where a polyline is
    valid if any of its nodes is, and invalid polylines have an all-zero embedding.

    Computed without the concatenations (same function, same gradients; fewer bytes):

    * Every pool, the final one included, runs over all L nodes with the padding nodes at 0: all
      features are >= 0 after ReLU, so that equals the max over the valid nodes whenever there is
      one, and 0 (the all-zero embedding) for a polyline with none. The gradients are those of
      the max over the valid nodes too: the two differ only in how a max of 0 shares its gradient
      among ties, and every 0 entry is a ReLU output at 0 or a masked node, which pass none back.
    * A stage after the first applies its linear to ``[f, pool(f)]`` as ``W_f f + (W_p pool(f) + b)``,
      the second term once per polyline, broadcast over its nodes.
    * The final max over ``[f, pool(f)]`` is ``[pool(f), pool(f)]``.

    With autograd, the published form keeps every [B, P, L, hidden] concatenation (and the -inf
    masked copy of its final max) for the backward; this one keeps the stages' [B, P, L, hidden/2]
    ReLU outputs: for the WOMD map in bf16 (1024 polylines x 20 nodes, hidden 256) 72.7 -> 32.2
    MiB of saved activations, node MLP included (CPU autocast count, benchmarks/memory_census.py).
    A pool linear with hooks (or not our :class:`Linear`) is called on the concatenation instead.
    """

    def __init__(self, in_dim: int, hidden_dim: int, n_layer: int = 3) -> None:
        super().__init__()
        if n_layer < 2:
            raise ValueError(f"PointNet needs n_layer >= 2 (node MLP + one pooling stage), got {n_layer}")
        if hidden_dim % 2:
            raise ValueError(f"PointNet hidden_dim must be even (stages concat two halves), got {hidden_dim}")
        self.node_mlp = MLP([in_dim, hidden_dim, hidden_dim])
        self.pool_linears = nn.ModuleList(Linear(hidden_dim, hidden_dim // 2) for _ in range(n_layer - 1))

    def forward(self, x: Tensor, valid: Tensor, *, with_invalid: bool = False):
        """(emb, token_valid); ``with_invalid``: (emb, token_valid, token_invalid), the complement
        too, for callers whose masks need it (no launch to negate it again)."""
        invalid = ~valid
        f = self.node_mlp(x, invalid=invalid)  # the first stage's input: hidden channels per node
        pooled = None
        for layer in self.pool_linears:
            if pooled is None:
                f = masked_relu(layer, f, invalid)
            elif type(layer) is Linear and not (layer._forward_hooks or layer._forward_pre_hooks):
                f = _pool_stage(layer, f, pooled, invalid)
            else:
                f = masked_relu(layer, torch.cat([f, pooled.expand_as(f)], dim=-1), invalid)
            pooled = f.amax(dim=2, keepdim=True)  # padding nodes are 0, features >= 0
        emb = torch.cat([pooled, pooled], dim=-1).squeeze(2)
        token_invalid = invalid.all(-1)
        return (emb, ~token_invalid, token_invalid) if with_invalid else (emb, ~token_invalid)


def _pool_stage(layer: nn.Module, f: Tensor, pooled: Tensor, invalid: Tensor) -> Tensor:
    """``relu(layer([f, pooled]))`` with padding nodes at 0, for f [B, P, L, C] and pooled
    [B, P, 1, C]: ``W_f f + (W_p pooled + b)``, the second term once per polyline."""
    weight, bias = _compute_weights(layer.weight, layer.bias, f)
    C = f.shape[-1]
    y = F.linear(f, weight[:, :C])
    y = y.add_(F.linear(pooled, weight[:, C:], bias))  # (the GEMM's backward needs no output)
    return F.relu(y.masked_fill_(invalid[..., None], 0.0), inplace=True)


def _compute_weights(weight: Tensor, bias: Optional[Tensor], x: Tensor) -> Tuple[Tensor, Optional[Tensor]]:
    """The weight and bias as autocast's F.linear would use them (cast to its dtype; cast once
    in inference, as :func:`linear` does), for callers that slice the weight first."""
    cast = _inference_casts(weight, bias, x)
    if cast is None:
        cast = _training_casts(weight, bias, x)
    if cast is not None:
        return cast
    device = x.device.type
    if not (torch.is_autocast_enabled(device) and weight.dtype == torch.float32):
        return weight, bias
    dtype = torch.get_autocast_dtype(device)
    return weight.to(dtype), (None if bias is None else bias.to(dtype))


class FullSelfAttention(nn.Module):
    """Plain multi-head self-attention among the G tokens of a group: ``x [..., G, D]``.

    Used among the anchors of one agent (no pose encoding, no mask). Parameters are named as the
    published ``AttentionRPE``. ``unused_rpe_dim`` adds a frozen ``mlp_rpe`` Linear that the
    forward never reads: the published anchor decoder builds its self-attention with an RPE
    projection it never uses, and carrying it keeps checkpoints round-tripping and the parameter
    count equal to the published one. It has ``requires_grad=False``.
    """

    def __init__(self, d_model: int, n_head: int, dropout: float = 0.0, bias: bool = True,
                 unused_rpe_dim: Optional[int] = None) -> None:
        super().__init__()
        if d_model % n_head:
            raise ValueError(f"d_model = {d_model} must be divisible by n_head = {n_head}")
        self.d_model, self.n_head, self.dropout = d_model, n_head, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.out_proj_weight = nn.Parameter(torch.empty(d_model, d_model))
        if bias:
            self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
            self.out_proj_bias = nn.Parameter(torch.zeros(d_model))
        else:
            self.register_parameter("in_proj_bias", None)
            self.register_parameter("out_proj_bias", None)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.xavier_uniform_(self.out_proj_weight)
        if unused_rpe_dim is not None:
            self.mlp_rpe = nn.Linear(unused_rpe_dim, 2 * d_model, bias=bias).requires_grad_(False)

    def forward(self, x: Tensor) -> Tensor:
        *lead, G, D = x.shape
        H = self.n_head
        # SDPA on 4-D [groups, H, G, dh] operands: torch.compile (inductor, torch 2.13 on CPU) returns
        # a wrongly shaped, wrong result for 5-D transposed ones (tests/test_hptr_compile.py)
        qkv = linear(x.reshape(-1, G, D), self.in_proj_weight, self.in_proj_bias)
        q, k, v = (t.transpose(1, 2) for t in qkv.reshape(-1, G, 3, H, D // H).unbind(2))  # [groups, H, G, dh]
        p = self.dropout if self.training else 0.0
        z = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        return linear(z.transpose(1, 2).reshape(*lead, G, D), self.out_proj_weight, self.out_proj_bias)


class FeedForward(nn.Module):
    """Pre-LN feed-forward residual: ``x + linear2(dropout(relu(linear1(norm(x)))))``.

    ``accumulate=True`` says ``x`` is a temporary the caller gives up: in inference (no autograd,
    no active dropout, no trace, x in the GEMMs' dtype) the residual sum is then written into x
    by the second GEMM (``x += h W2^T``, beta = 1), and linear2's bias rides on a column of ones
    that linear1 appends to h (a zero weight row with bias 1, through the ReLU): two GEMMs and no
    add launch, the same values up to one rounding fewer. ``normed``: ``self.norm(x)`` when the
    caller has it (:func:`add_then_norm`).
    """

    def __init__(self, d_model: int, d_ff: int, dropout: float) -> None:
        super().__init__()
        self.norm = LayerNorm(d_model)
        self.linear1 = Linear(d_model, d_ff)
        self.linear2 = Linear(d_ff, d_model)
        self.dropout_inner = nn.Dropout(dropout)
        self.dropout_out = nn.Dropout(dropout)

    def forward(self, x: Tensor, *, accumulate: bool = False, normed: Optional[Tensor] = None) -> Tensor:
        n = self.norm(x) if normed is None else normed
        if accumulate and self._accumulates(x, n):
            return self._accumulate(x, n)
        inner, l1 = self.dropout_inner, self.linear1
        if (self.training and 0.0 < inner.p < 1.0 and type(inner) is nn.Dropout and not inner._forward_hooks
                and not inner._forward_pre_hooks and not torch.compiler.is_compiling()
                and tracked(n, l1.weight, l1.bias)):
            a = ReluDropout.apply(l1(n), inner.p)
        else:
            a = inner(linear_relu(l1, n))
        return x + self.dropout_out(self.linear2(a))

    def _accumulates(self, x: Tensor, n: Tensor) -> bool:
        l1, l2 = self.linear1, self.linear2
        device = x.device.type
        dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else l1.weight.dtype
        dropout_on = self.training and (self.dropout_inner.p > 0 or self.dropout_out.p > 0)
        return (type(l1) is Linear and type(l2) is Linear and l1.bias is not None and l2.bias is not None
                and not (l1._forward_hooks or l1._forward_pre_hooks or l2._forward_hooks or l2._forward_pre_hooks)
                and not dropout_on and not torch.compiler.is_compiling() and x.dtype == dtype
                and x.is_contiguous() and x.numel() > 0 and x.shape[-1] % (16 // x.element_size()) == 0
                and not tracked(x, n, l1.weight, l1.bias, l2.weight, l2.bias, *self.norm.parameters())
                and l1.weight.dtype in (dtype, torch.float32) and l2.weight.dtype == l1.weight.dtype)

    def _accumulate(self, x: Tensor, n: Tensor) -> Tensor:
        dtype = x.dtype
        w1, b1, w2 = _ones_column_weights(self.linear1, self.linear2, dtype)
        with torch.autocast(x.device.type, enabled=False):
            if n.dtype != dtype:
                n = n.to(dtype)
            h = torch._addmm_activation(b1, n.reshape(-1, n.shape[-1]), w1.t())  # [rows, d_ff | 1 | 0]
            x.view(-1, x.shape[-1]).addmm_(h, w2.t())
        return x


class ReluDropout(torch.autograd.Function):
    """``dropout(relu(x), p)`` (training) that keeps only its output for the backward.

    Composed from autograd's ops, the ReLU keeps its output and the dropout its mask; the next
    linear keeps the dropout's output as its input anyway. From that output y alone:
    d/dx = (y > 0) / (1 - p), since y > 0 exactly where the ReLU passed and the dropout kept.
    Same values and the same random draw (one ``F.dropout`` of x's shape) as the composition,
    the same gradients; per WOMD intra-map FFN in bf16 (1024 tokens x d_ff 1024) 3 MiB less
    saved (the ReLU's 2 MiB output and the 1 MiB mask). Eager only: inductor plans its own
    saved tensors, so a compiled FeedForward keeps the composition."""

    @staticmethod
    def forward(ctx, x: Tensor, p: float) -> Tensor:
        y = F.dropout(F.relu(x), p, training=True)
        ctx.save_for_backward(y)
        ctx.scale = 1.0 / (1.0 - p)
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        (y,) = ctx.saved_tensors
        # two launches, as the composition's dropout and ReLU backwards (the same products)
        return torch.ops.aten.threshold_backward(grad, y, 0.0).mul_(ctx.scale), None


def _ones_column_weights(linear1: nn.Module, linear2: nn.Module, dtype: torch.dtype) -> Tuple[Tensor, Tensor, Tensor]:
    """(W1 with zero rows appended, b1 with [1, 0, ...] appended, [W2 | b2 | 0]) in ``dtype``: the
    extra rows make relu(linear1(x)) end in a column of ones that multiplies b2 in linear2's GEMM.
    Rows padded to 16 bytes so that both GEMMs keep aligned shapes."""
    extra = 16 // torch.empty((), dtype=dtype).element_size()
    w1, b1, w2, b2 = linear1.weight, linear1.bias, linear2.weight, linear2.bias
    d_ff = w1.shape[0]

    def first():
        return torch.cat([w1.detach().to(dtype), w1.new_zeros(extra, w1.shape[1], dtype=dtype)])

    def first_bias():
        tail = b1.new_zeros(extra, dtype=dtype)
        tail[0] = 1.0
        return torch.cat([b1.detach().to(dtype), tail])

    def second():
        w = w2.new_zeros(w2.shape[0], d_ff + extra, dtype=dtype)
        w[:, :d_ff] = w2.detach()
        w[:, d_ff] = b2.detach()
        return w

    return (derived(w1, ("ones column", dtype), first), derived(b1, ("ones column", dtype), first_bias),
            derived(w2, ("ones column", dtype), second, also=(b2,)))


class TransformerLayer(nn.Module):
    """One HPTR transformer layer (see the module docstring for the exact function).

    Args:
        d_model, n_head, d_ff, dropout: sizes and dropout (dropout acts on the attention weights
            and on each residual branch, as published; none of it is active in eval mode).
        self_attention: ``None`` (encoder layer), ``"knarpe"`` (KNARPE self-attention among the
            query tokens, the enhance-TL/agent layers) or ``"full"`` (plain attention among the G
            queries of a group, the anchor decoder).
        d_rpe: size of the relative pose encoding (default d_model).
        backend: KNARPE backend of every KnarpeAttention in the layer.
        unused_rpe_dim: see :class:`FullSelfAttention` (only with ``self_attention="full"``).
    """

    def __init__(self, d_model: int, n_head: int, d_ff: int, dropout: float, *,
                 self_attention: Optional[str] = None, d_rpe: Optional[int] = None, backend: str = "auto",
                 unused_rpe_dim: Optional[int] = None) -> None:
        super().__init__()
        if self_attention not in SELF_ATTENTION_KINDS:
            raise ValueError(f"self_attention must be one of {SELF_ATTENTION_KINDS}, got {self_attention!r}")
        self.self_attention = self_attention
        if self_attention is not None:
            self.self_norm = LayerNorm(d_model)
            if self_attention == "knarpe":
                self.self_attn = KnarpeAttention(d_model, n_head, d_rpe=d_rpe, dropout=dropout, backend=backend)
            else:
                self.self_attn = FullSelfAttention(d_model, n_head, dropout=dropout, unused_rpe_dim=unused_rpe_dim)
            self.self_dropout = nn.Dropout(dropout)
        self.query_norm = LayerNorm(d_model)
        self.context_norm = LayerNorm(d_model)
        self.cross_attn = KnarpeAttention(d_model, n_head, d_rpe=d_rpe, dropout=dropout, backend=backend)
        self.cross_dropout = nn.Dropout(dropout)
        self.ff = FeedForward(d_model, d_ff, dropout)

    def forward(self, x: Tensor, x_pose: Tensor, context_normed: Tensor, context_pose: Tensor, context_knn: Knn,
                *, self_knn: Optional[Knn] = None, x_invalid: Optional[Tensor] = None) -> Tensor:
        """
        Args:
            x: query tokens [B, M, D], or [B, M, G, D] (G queries sharing one pose; only with
                ``self_attention`` None or "full").
            x_pose: [B, M, 3] global poses of the queries.
            context_normed: [B, N, D] context tokens ALREADY passed through ``self.context_norm``
                (the caller normalises, so that a static context, the map, is normalised once).
            context_pose: [B, N, 3].
            context_knn: (idx, masked) [B, M, k] neighbours of each query in the context.
            self_knn: (idx, masked) neighbours among the queries (``self_attention="knarpe"``).
            x_invalid: [B, M] bool; where True the layer's output is set to 0.
        """
        # each residual sum and the norm that follows it as one step (add_then_norm)
        fused = self.cross_attn.backend == "triton" or (self.cross_attn.backend == "auto" and x.is_cuda)
        if self.self_attention == "knarpe":
            if self_knn is None:
                raise ValueError("self_knn is required by a layer with KNARPE self-attention")
            s = self.self_norm(x)
            x, q = add_then_norm(x, self.self_dropout(self.self_attn(s, s, x_pose, x_pose, knn=self_knn)),
                                 self.query_norm, fused)
        elif self.self_attention == "full":
            x, q = add_then_norm(x, self.self_dropout(self.self_attn(self.self_norm(x))), self.query_norm, fused)
        else:
            q = self.query_norm(x)
        a = self.cross_attn(q, context_normed, x_pose, context_pose, knn=context_knn)
        x, n = add_then_norm(x, self.cross_dropout(a), self.ff.norm, fused)
        x = self.ff(x, accumulate=True, normed=n)  # x is the new sum, a temporary
        if x_invalid is not None:
            x = x.masked_fill(x_invalid.reshape(*x_invalid.shape, *([1] * (x.dim() - 2))), 0.0)
        return x
