"""``KnarpeAttention``: the drop-in module.

Its parameters are named and shaped exactly as the published HPTR ``AttentionRPE`` (with
``d_rpe > 0`` and ``apply_q_rpe=False``), so a published state dict loads unchanged.
"""

from __future__ import annotations

import weakref
from typing import Optional, Tuple, Union

import torch
from torch import Tensor, nn

from .dispatch import BACKENDS, BackendChoice, explain_backend
from .encoding import check_d_rpe
from .functional import knarpe_attention
from .graphed import ModuleGraphs, needs_autograd, why_not_graphed

_NO_TENSOR = (type(None), int, float)  # a dist_limit the graph signature takes as a constant


class KnarpeAttention(nn.Module):
    """K-nearest-neighbour attention with relative pose encoding.

    Args:
        d_model: feature size D of queries and keys.
        n_head: number of heads H (D must be divisible by H).
        d_rpe: size of the relative pose encoding (default D; a multiple of 8).
        dropout: dropout probability on the attention weights (training only).
        bias: whether the projections have biases.
        backend: "auto", "triton", "native" or "reference" (see ``explain_backend``).
        cuda_graphs: replay calls from CUDA graphs the module captures itself, one per call
            signature (``knarpe_kernels.graphed``): an eager call is bound by the host, a replay
            is one launch. Inference calls replay one graph; training calls (autograd on) a
            forward graph inside an autograd node whose backward replays a backward graph.
            Calls on CPU, under torch.compile or inside another capture stay eager
            (``why_not_graphed``). False (default) keeps every call eager; an int sets how many
            signatures keep graphs (True: 4); ``module.cuda_graphs.training = False`` keeps
            training calls eager.
    """

    def __init__(self, d_model: int, n_head: int, d_rpe: Optional[int] = None, dropout: float = 0.0,
                 bias: bool = True, backend: str = "auto", cuda_graphs: Union[bool, int] = False) -> None:
        super().__init__()
        for name, value in (("d_model", d_model), ("n_head", n_head)):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if d_model % n_head:
            raise ValueError(f"d_model = {d_model} must be divisible by n_head = {n_head}")
        d_rpe = d_model if d_rpe is None else d_rpe
        check_d_rpe(d_rpe)
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        if backend != "auto" and backend not in BACKENDS:
            raise ValueError(f"backend must be 'auto' or one of {BACKENDS}, got {backend!r}")
        self.d_model, self.n_head, self.d_head, self.d_rpe = d_model, n_head, d_model // n_head, d_rpe
        if not isinstance(cuda_graphs, int) or (not isinstance(cuda_graphs, bool) and cuda_graphs < 1):
            raise ValueError(f"cuda_graphs must be a bool or an int >= 1 (graphs kept), got {cuda_graphs!r}")
        self.dropout, self.backend = dropout, backend
        self.cuda_graphs: Optional[ModuleGraphs] = None
        if cuda_graphs:
            self.cuda_graphs = ModuleGraphs(max_graphs=4 if cuda_graphs is True else int(cuda_graphs))
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.out_proj_weight = nn.Parameter(torch.empty(d_model, d_model))
        if bias:
            self.in_proj_bias = nn.Parameter(torch.empty(3 * d_model))
            self.out_proj_bias = nn.Parameter(torch.empty(d_model))
        else:
            self.register_parameter("in_proj_bias", None)
            self.register_parameter("out_proj_bias", None)
        self.mlp_rpe = nn.Linear(d_rpe, 2 * d_model, bias=bias)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.xavier_uniform_(self.out_proj_weight)
        if self.in_proj_bias is not None:
            nn.init.zeros_(self.in_proj_bias)
            nn.init.zeros_(self.out_proj_bias)
        self.mlp_rpe.reset_parameters()

    def extra_repr(self) -> str:
        return (f"d_model={self.d_model}, n_head={self.n_head}, d_rpe={self.d_rpe}, dropout={self.dropout}, "
                f"bias={self.in_proj_bias is not None}, backend={self.backend!r}"
                + (f", cuda_graphs={self.cuda_graphs.max_graphs}" if self.cuda_graphs is not None else ""))

    def forward(self, q: Tensor, kv: Tensor, q_pose: Tensor, kv_pose: Tensor, k: Optional[int] = None, *,
                kv_invalid: Optional[Tensor] = None, q_invalid: Optional[Tensor] = None,
                dist_limit: Union[None, float, Tensor] = None, knn: Optional[Tuple[Tensor, Tensor]] = None,
                return_knn: bool = False):
        """Attend from each query to its k nearest keys.

        Args:
            q: [B, M, D], or [B, M, G, D] for G queries sharing one pose and neighbour list.
            kv: [B, N, D] key/value token features.
            q_pose, kv_pose: [B, M, 3], [B, N, 3] global poses (x, y, yaw in radians).
            k: neighbours per query (may be omitted when ``knn`` is given).
            kv_invalid: [B, N] bool, True marks padding keys.
            q_invalid: [B, M] bool, True marks padding queries (their output is 0).
            dist_limit: float or [B, M] tensor; farther neighbours are masked.
            knn: ``(idx, masked)`` from ``knn_select`` or an earlier ``return_knn``: reuse it.
            return_knn: also return the selection, for the next layer of a stack.
        Returns:
            output of q's shape (exactly 0 for queries with no unmasked neighbour), and the
            selection when ``return_knn``.
        """
        graphs = self.cuda_graphs
        # a parametrized module stays eager before its weights are computed (each access recomputes them)
        weights = None if graphs is None or _parametrized(self) else self._weights()
        if weights is not None and self._graphable(q, kv, q_pose, kv_pose, k, kv_invalid, q_invalid, dist_limit, knn,
                                                   weights):
            tensors = (q, kv, q_pose, kv_pose, kv_invalid, q_invalid,
                       dist_limit if isinstance(dist_limit, Tensor) else None,
                       *(knn if knn is not None else (None, None)))
            constant_limit = None if isinstance(dist_limit, Tensor) else dist_limit
            constants = (k, constant_limit, return_knn, knn is not None, self.backend, self.training, self.dropout,
                         *(None if p is None else (p.data_ptr(), p.dtype, p.requires_grad) for p in weights))
            return graphs(_graphable_run(weakref.ref(self), k, constant_limit, return_knn, knn is not None),
                          tensors, constants, weights)
        return self._eager(q, kv, q_pose, kv_pose, k, kv_invalid, q_invalid, dist_limit, knn, return_knn)

    def _weights(self):
        return (self.in_proj_weight, self.in_proj_bias, self.out_proj_weight, self.out_proj_bias,
                self.mlp_rpe.weight, self.mlp_rpe.bias)

    def _graphable(self, q, kv, q_pose, kv_pose, k, kv_invalid, q_invalid, dist_limit, knn, weights) -> bool:
        """Whether this call may go through the graphs: well-formed enough to have a signature
        (anything else runs eagerly, where the checks name what is wrong) and ``why_not_graphed``."""
        if not all(isinstance(t, Tensor) for t in (q, kv, q_pose, kv_pose)):
            return False
        if not all(t is None or isinstance(t, Tensor) for t in (kv_invalid, q_invalid)):
            return False
        if not (isinstance(dist_limit, (Tensor, *_NO_TENSOR)) and (k is None or type(k) is int)):
            return False
        if knn is not None and not (isinstance(knn, (tuple, list)) and len(knn) == 2
                                    and all(isinstance(t, Tensor) for t in knn)):
            return False
        if why_not_graphed(q.device) is not None:
            return False
        tensors = (q, kv, q_pose, kv_pose, kv_invalid, q_invalid, dist_limit if isinstance(dist_limit, Tensor) else None)
        return self.cuda_graphs.why_not(needs_autograd(tensors, weights)) is None

    def _eager(self, q, kv, q_pose, kv_pose, k, kv_invalid, q_invalid, dist_limit, knn, return_knn, weights=None):
        # weights: stand-ins for ``_weights()`` (a training capture differentiates aliases of them)
        w_in, b_in, w_out, b_out, w_rpe, b_rpe = self._weights() if weights is None else weights
        return knarpe_attention(
            q, kv, q_pose, kv_pose, k, in_proj_weight=w_in, in_proj_bias=b_in,
            out_proj_weight=w_out, out_proj_bias=b_out, rpe_weight=w_rpe, rpe_bias=b_rpe, n_head=self.n_head,
            kv_invalid=kv_invalid, q_invalid=q_invalid, dist_limit=dist_limit, knn=knn, return_knn=return_knn,
            dropout_p=self.dropout, training=self.training, backend=self.backend)

    def explain_backend(self, q: Tensor, k: int = 1) -> BackendChoice:
        """Which backend ``forward`` would run on for queries like ``q``, and why not the others."""
        return explain_backend(q, self, k=k)

    def why_not_graphed(self, q: Tensor) -> Optional[str]:
        """None when a call with queries like ``q`` would go through the module's CUDA graphs now,
        else why it runs eagerly."""
        if self.cuda_graphs is None:
            return "the module was built with cuda_graphs=False"
        return (why_not_graphed(q.device) or _parametrized(self)
                or self.cuda_graphs.why_not(needs_autograd((q,), self._weights())))

    def why_not_absorbed(self, q: Tensor, kv: Tensor, knn=None, kv_invalid: Optional[Tensor] = None
                         ) -> Optional[str]:
        """None when a triton call with these tensors would take v33's absorbed key projections
        (few queries over many keys: no [B, N, 2D] key projection; design.md section 4), else why
        it keeps the standard path."""
        from .triton.absorbed import why_not_absorbed
        from .triton.attention_fwd import FUSE_SELECTION

        return why_not_absorbed(q, kv, knn, kv_invalid, self.n_head, self._weights(), FUSE_SELECTION)


def _parametrized(module: nn.Module) -> Optional[str]:
    """Why a module with parametrizations (weight_norm, spectral_norm, ``register_parametrization``)
    runs eagerly: its weights are new tensors on every access, which no graph can read."""
    if nn.utils.parametrize.is_parametrized(module) or nn.utils.parametrize.is_parametrized(module.mlp_rpe):
        return ("the module's weights are parametrized (weight_norm, spectral_norm, register_parametrization): "
                "they are recomputed on every access, which a graph cannot read")
    return None


def _graphable_run(module_ref, k, dist_limit, return_knn: bool, has_knn: bool):
    """The call a graph captures, over the graph's tensor arguments; holds the module weakly (the
    module holds its graphs)."""

    def run(q, kv, q_pose, kv_pose, kv_invalid, q_invalid, limit_tensor, knn_idx, knn_masked, weights=None):
        module = module_ref()
        if module is None:
            raise RuntimeError("the KnarpeAttention module of this graph was freed")
        limit = limit_tensor if limit_tensor is not None else dist_limit
        return module._eager(q, kv, q_pose, kv_pose, k, kv_invalid, q_invalid, limit,
                             (knn_idx, knn_masked) if has_knn else None, return_knn, weights)
    return run
