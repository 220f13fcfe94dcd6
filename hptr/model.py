"""HPTR (Zhang et al., NeurIPS 2023), scene-centric with relative poses, on KNARPE attention.

The function is the published ``SceneCentricRelative`` (zhejz/HPTR, ``src/models/sc_relative.py``,
WOMD configuration ``configs/model/scr_womd.yaml``) in eval mode:

1. Intra-class encoders: PointNet for map polylines and agent histories, an MLP for traffic
   lights (their current state).
2. Intra-map encoder: KNARPE layers among map tokens (one neighbour selection for all layers).
3. Enhance traffic lights: each layer attends among lights, then to the map.
4. Enhance agents: each layer attends among agents, then to map + lights.
5. Anchor decoder: learnable anchors per agent type, combined with each agent token; each layer
   attends among the anchors of one agent (plain attention), then to all tokens (map + lights +
   agents) through the agent's neighbours, shared by its anchors (KNARPE with G = n_anchors).
6. Heads: a confidence logit and a trajectory of ``n_future_steps x n_pred_channels`` per anchor.

Neighbours are selected once per block and reused by every layer of it (``knn=``); a token's
neighbours are the k nearest valid tokens of the other set, masked beyond the distance limit of
the query (per agent type for agents). Padding queries get only masked neighbours, so their
attention output is exactly 0, as in the published code (where their distances are +inf).
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from knarpe_kernels import knn_select

from .layers import MLP, Knn, Linear, PointNet, TransformerLayer, batched_training_casts

BACKEND_CHOICES = ("auto", "triton", "native", "reference")


@dataclasses.dataclass
class MapEncoding:
    """Everything that depends on the map alone (computed once per map by :meth:`HPTR.encode_map`).

    Attributes:
        emb: [B, M, D] map tokens after the intra-map encoder (0 for padding polylines).
        valid: [B, M] bool, a polyline is valid if any of its nodes is; invalid: its complement.
        pose: [B, M, 3] the polylines' global poses.
        knn: map-to-map selection (idx, masked) [B, M, min(k_map, M)] of the intra-map encoder.
        context_tl, context_agent, context_anchor: ``context_norm(emb)`` of every layer of the
            enhance-TL, enhance-agent and anchor-decoder blocks (the map part of their contexts).
    """

    emb: Tensor
    valid: Tensor
    invalid: Tensor
    pose: Tensor
    knn: Knn
    context_tl: List[Tensor]
    context_agent: List[Tensor]
    context_anchor: List[Tensor]

    @property
    def batch_size(self) -> int:
        return self.emb.shape[0]


class AgentAnchors(nn.Module):
    """Learnable anchors per agent type, combined with each agent token.

    ``embedding [n_types, n_anchors, D]`` is picked by the (one-hot) agent type; each anchor is
    concatenated after the agent's token and mapped back to D by ``combine`` (no bias). Padding
    agents get all-zero anchors.
    """

    def __init__(self, n_types: int, n_anchors: int, d_model: int, init_scale: float = 5.0) -> None:
        super().__init__()
        embedding = torch.empty(n_types, n_anchors, d_model)
        nn.init.xavier_normal_(embedding)
        self.embedding = nn.Parameter(embedding * init_scale)
        self.combine = Linear(2 * d_model, d_model, bias=False)

    def forward(self, agent_emb: Tensor, agent_type: Tensor, agent_valid: Optional[Tensor] = None, *,
                agent_invalid: Optional[Tensor] = None) -> Tensor:
        """Anchors of padding agents are 0; give ``agent_valid`` or its complement ``agent_invalid``."""
        if (agent_valid is None) == (agent_invalid is None):
            raise ValueError("AgentAnchors takes one of agent_valid and agent_invalid")
        anchors = torch.einsum("bat,tgd->bagd", agent_type, self.embedding)  # [B, A, G, D]
        x = self.combine(torch.cat([agent_emb[:, :, None].expand_as(anchors), anchors], dim=-1))
        if agent_invalid is None:
            agent_invalid = ~agent_valid
        return x.masked_fill(agent_invalid[:, :, None, None], 0.0)


# The streaming step's five neighbour selections fill 40-64 programs each on a GPU of 132 SMs and
# depend on no feature: on a side stream they overlap the encoders and the enhance-TL layers
# (docs/perf-notes.md, v19). False runs them in line (A/B runs; the values are the same).
SELECTIONS_ON_SIDE_STREAM = True
_SIDE_STREAMS = threading.local()  # per thread and device, made at first use (never at import)


class _SideStream:
    """Work forked from the current CUDA stream onto a side stream, awaited through events.

    ``with side:`` runs its block on the side stream (after everything queued so far on the
    current one); ``record(*tensors)`` marks a point there and keeps the tensors' memory from
    being reused before the current stream is done with them; ``wait(point)`` makes the current
    stream wait for it; ``join()`` waits for all of it (a capture must end with every forked
    stream joined). In line (CPU, under torch.compile, or switched off), each of these is a no-op.
    """

    def __init__(self, main=None, side=None) -> None:
        self.main, self.side, self._context = main, side, None

    @classmethod
    def fork(cls, like: Tensor) -> "_SideStream":
        """A side stream of ``like``'s device; in line unless ``like`` is a plain CUDA tensor
        outside a trace (fake and functional tensors of torch.compile / export are subclasses)."""
        if not (SELECTIONS_ON_SIDE_STREAM and type(like) is torch.Tensor and like.is_cuda
                and not torch.compiler.is_compiling()):
            return cls()
        device = like.device
        main = torch.cuda.current_stream(device)
        # per thread: another thread's step (or its capture) never queues work on this one's stream
        streams = _SIDE_STREAMS.__dict__.setdefault("by_device", {})
        side = streams.get(device)
        if side is None:
            side = streams[device] = torch.cuda.Stream(device)
        if side.stream_id == main.stream_id:  # streams come from a pool: the step may run on ours
            return cls()
        side.wait_stream(main)
        return cls(main, side)

    def __enter__(self) -> "_SideStream":
        if self.side is not None:
            self._context = torch.cuda.stream(self.side)
            self._context.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._context is not None:
            self._context.__exit__(*exc)
            self._context = None

    def record(self, *tensors: Tensor):
        if self.side is None:
            return None
        for t in tensors:
            t.record_stream(self.main)  # made on the side stream, read on the main one
        event = torch.cuda.Event()
        event.record(self.side)
        return event

    def wait(self, event) -> None:
        if event is not None:
            self.main.wait_event(event)

    def join(self) -> None:
        if self.side is not None:
            self.main.wait_stream(self.side)


class HPTR(nn.Module):
    """HPTR for motion prediction; ``HPTR()`` is the paper's WOMD configuration (15,141,841 parameters).

    Args:
        hidden_dim, n_head: token size D and attention heads.
        d_ff: feed-forward size (default 4 D). dropout: everywhere in the transformer layers.
        d_rpe: relative pose encoding size (default D).
        agent_attr_dim, map_attr_dim, tl_attr_dim: input attribute widths.
        n_pointnet_layers: layers of the map and agent PointNets; n_tl_mlp_layers: of the TL MLP.
        n_intra_map_layers, n_enhance_tl_layers, n_enhance_agent_layers, n_anchor_layers.
        k_map: neighbours of a map token among map tokens (intra-map encoder).
        k_tl_self, k_tl_map: of a traffic light among lights / map tokens.
        k_agent_self, k_agent_context: of an agent among agents / map + light tokens.
        k_anchor_context: of an agent (shared by its anchors) among all tokens.
        n_anchors, n_agent_types, anchor_init_scale: learnable anchors.
        n_future_steps, n_pred_channels: trajectory head output per anchor.
        dist_limit_map, dist_limit_tl: neighbours farther than this are masked (metres).
        dist_limit_agent: one limit per agent type (vehicle, pedestrian, cyclist).
        backend: KNARPE backend for every attention layer and neighbour selection.
        keep_unused_published_params: carry the published anchor self-attention's RPE projection,
            which its forward never uses (frozen), so that published checkpoints round-trip and
            the parameter count matches; ``False`` drops it (the loader then ignores those keys).

    ``forward`` takes the published ``SceneCentricRelative.forward`` inputs and returns
    ``(valid [B, A], conf [1, B, A, n_anchors], pred [1, B, A, n_anchors, n_future_steps,
    n_pred_channels])``; the leading 1 is the published decoder-ensemble dimension.
    """

    def __init__(
        self,
        *,
        hidden_dim: int = 256,
        n_head: int = 4,
        d_ff: Optional[int] = None,
        dropout: float = 0.1,
        d_rpe: Optional[int] = None,
        agent_attr_dim: int = 29,
        map_attr_dim: int = 38,
        tl_attr_dim: int = 5,
        n_pointnet_layers: int = 3,
        n_tl_mlp_layers: int = 3,
        n_intra_map_layers: int = 6,
        n_enhance_tl_layers: int = 2,
        n_enhance_agent_layers: int = 2,
        n_anchor_layers: int = 2,
        k_map: int = 36,
        k_tl_self: int = 36,
        k_tl_map: int = 72,
        k_agent_self: int = 36,
        k_agent_context: int = 144,
        k_anchor_context: int = 360,
        n_anchors: int = 6,
        n_agent_types: int = 3,
        anchor_init_scale: float = 5.0,
        n_future_steps: int = 80,
        n_pred_channels: int = 9,
        dist_limit_map: float = 1500.0,
        dist_limit_tl: float = 1000.0,
        dist_limit_agent: Sequence[float] = (1500.0, 500.0, 1000.0),
        backend: str = "auto",
        keep_unused_published_params: bool = True,
    ) -> None:
        super().__init__()
        d_ff = 4 * hidden_dim if d_ff is None else d_ff
        d_rpe = hidden_dim if d_rpe is None else d_rpe
        if backend not in BACKEND_CHOICES:
            raise ValueError(f"backend must be one of {BACKEND_CHOICES}, got {backend!r}")
        for name, k in (("k_map", k_map), ("k_tl_self", k_tl_self), ("k_tl_map", k_tl_map),
                        ("k_agent_self", k_agent_self), ("k_agent_context", k_agent_context),
                        ("k_anchor_context", k_anchor_context)):
            if isinstance(k, bool) or not isinstance(k, int) or k <= 0:
                raise ValueError(f"{name} must be a positive int, got {k!r}")
        if len(dist_limit_agent) != n_agent_types:
            raise ValueError(f"dist_limit_agent needs one limit per agent type ({n_agent_types}), "
                             f"got {list(dist_limit_agent)}")
        self.config: Dict[str, object] = dict(
            hidden_dim=hidden_dim, n_head=n_head, d_ff=d_ff, dropout=dropout, d_rpe=d_rpe,
            agent_attr_dim=agent_attr_dim, map_attr_dim=map_attr_dim, tl_attr_dim=tl_attr_dim,
            n_pointnet_layers=n_pointnet_layers, n_tl_mlp_layers=n_tl_mlp_layers,
            n_intra_map_layers=n_intra_map_layers, n_enhance_tl_layers=n_enhance_tl_layers,
            n_enhance_agent_layers=n_enhance_agent_layers, n_anchor_layers=n_anchor_layers,
            k_map=k_map, k_tl_self=k_tl_self, k_tl_map=k_tl_map, k_agent_self=k_agent_self,
            k_agent_context=k_agent_context, k_anchor_context=k_anchor_context, n_anchors=n_anchors,
            n_agent_types=n_agent_types, anchor_init_scale=anchor_init_scale, n_future_steps=n_future_steps,
            n_pred_channels=n_pred_channels, dist_limit_map=float(dist_limit_map),
            dist_limit_tl=float(dist_limit_tl), dist_limit_agent=[float(x) for x in dist_limit_agent],
            backend=backend, keep_unused_published_params=keep_unused_published_params,
        )
        self.hidden_dim, self.n_anchors = hidden_dim, n_anchors
        self.n_future_steps, self.n_pred_channels = n_future_steps, n_pred_channels
        self.agent_attr_dim, self.map_attr_dim, self.tl_attr_dim = agent_attr_dim, map_attr_dim, tl_attr_dim
        self.n_agent_types = n_agent_types
        self.k_map, self.k_tl_self, self.k_tl_map = k_map, k_tl_self, k_tl_map
        self.k_agent_self, self.k_agent_context, self.k_anchor_context = k_agent_self, k_agent_context, k_anchor_context
        self.dist_limit_map, self.dist_limit_tl = float(dist_limit_map), float(dist_limit_tl)
        self.backend = backend
        # knn_select has no separate native backend; "native" attention still selects with "auto"
        self._knn_backend = "auto" if backend == "native" else backend
        self.register_buffer("dist_limit_agent", torch.tensor([float(x) for x in dist_limit_agent]),
                             persistent=False)

        def layers(n: int, self_attention: Optional[str] = None, unused_rpe_dim: Optional[int] = None):
            return nn.ModuleList(
                TransformerLayer(hidden_dim, n_head, d_ff, dropout, self_attention=self_attention, d_rpe=d_rpe,
                                 backend=backend, unused_rpe_dim=unused_rpe_dim)
                for _ in range(n))

        self.map_encoder = PointNet(map_attr_dim, hidden_dim, n_pointnet_layers)
        self.agent_encoder = PointNet(agent_attr_dim, hidden_dim, n_pointnet_layers)
        self.tl_encoder = MLP([tl_attr_dim] + [hidden_dim] * n_tl_mlp_layers)
        self.intra_map = layers(n_intra_map_layers)
        self.enhance_tl = layers(n_enhance_tl_layers, "knarpe")
        self.enhance_agent = layers(n_enhance_agent_layers, "knarpe")
        self.anchors = AgentAnchors(n_agent_types, n_anchors, hidden_dim, anchor_init_scale)
        self.anchor_decoder = layers(n_anchor_layers, "full", d_rpe if keep_unused_published_params else None)
        self.confidence_head = MLP([hidden_dim, 2 * hidden_dim, 2 * hidden_dim, 1], final_relu=False)
        self.trajectory_head = MLP([hidden_dim, 2 * hidden_dim, 2 * hidden_dim, n_future_steps * n_pred_channels],
                                   final_relu=False)

    # ------------------------------------------------------------------------------------------
    def forward(self, agent_valid: Tensor, agent_type: Tensor, agent_attr: Tensor, agent_pose: Tensor,
                map_valid: Tensor, map_attr: Tensor, map_pose: Tensor, tl_valid: Tensor, tl_attr: Tensor,
                tl_pose: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """Predict from one scene (inputs as the published ``SceneCentricRelative.forward``).

        Args:
            agent_valid: [B, A, T] bool, per history step.
            agent_type: [B, A, n_agent_types] one-hot (bool or float): vehicle, pedestrian, cyclist.
            agent_attr: [B, A, T, agent_attr_dim], local to the agent's current pose.
            agent_pose: [B, A, 3] global (x, y, yaw) at the current step.
            map_valid: [B, M, L] bool, per polyline node.
            map_attr: [B, M, L, map_attr_dim], local to the polyline's first node.
            map_pose: [B, M, 3] global pose of the polyline's first node.
            tl_valid: [B, S, L_tl] bool (S = 1: the current step; S steps are flattened to tokens).
            tl_attr: [B, S, L_tl, tl_attr_dim]. tl_pose: [B, S, L_tl, 3] global.

        Returns:
            valid [B, A] (an agent is valid if any history step is), conf [1, B, A, n_anchors]
            (logits, 0 for padding agents), pred [1, B, A, n_anchors, n_future_steps,
            n_pred_channels] (0 for padding agents).
        """
        shapes = self._check_map_inputs(map_valid, map_attr, map_pose)
        self._check_step_inputs(shapes, agent_valid, agent_type, agent_attr, agent_pose, tl_valid, tl_attr, tl_pose)
        with batched_training_casts(self, map_attr.device):  # training under autocast: one cast of the weights
            return self._predict(self._encode_map(map_valid, map_attr, map_pose),
                                 agent_valid, agent_type, agent_attr, agent_pose, tl_valid, tl_attr, tl_pose)

    def encode_map(self, map_valid: Tensor, map_attr: Tensor, map_pose: Tensor) -> MapEncoding:
        """The map part of the forward, done once per map (see :meth:`stream`)."""
        self._check_map_inputs(map_valid, map_attr, map_pose)
        return self._encode_map(map_valid, map_attr, map_pose)

    def stream(self, map_valid: Tensor, map_attr: Tensor, map_pose: Tensor):
        """Encode a map once and return a :class:`hptr.stream.StreamSession` predicting from it."""
        from .stream import StreamSession

        return StreamSession(self, self.encode_map(map_valid, map_attr, map_pose))

    # ------------------------------------------------------------------------------------------
    def _select(self, q_pose: Tensor, kv_pose: Tensor, k: int, kv_invalid: Tensor, q_invalid: Tensor,
                dist_limit) -> Knn:
        """Neighbour selection of one block; padding queries get only masked slots.

        k is capped at the number of keys (a shape, never a value): the published code then
        takes all keys, and so does a selection of that size.
        """
        k = max(1, min(k, kv_pose.shape[1]))
        return knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid, dist_limit=dist_limit, q_invalid=q_invalid,
                          backend=self._knn_backend)

    def _encode_map(self, map_valid: Tensor, map_attr: Tensor, map_pose: Tensor) -> MapEncoding:
        emb, valid, invalid = self.map_encoder(map_attr, map_valid, with_invalid=True)
        knn = self._select(map_pose, map_pose, self.k_map, invalid, invalid, self.dist_limit_map)
        for layer in self.intra_map:
            emb = layer(emb, map_pose, layer.context_norm(emb), map_pose, knn, x_invalid=invalid)
        return MapEncoding(
            emb=emb, valid=valid, invalid=invalid, pose=map_pose, knn=knn,
            context_tl=[layer.context_norm(emb) for layer in self.enhance_tl],
            context_agent=[layer.context_norm(emb) for layer in self.enhance_agent],
            context_anchor=[layer.context_norm(emb) for layer in self.anchor_decoder],
        )

    def _predict(self, map_enc: MapEncoding, agent_valid: Tensor, agent_type: Tensor, agent_attr: Tensor,
                 agent_pose: Tensor, tl_valid: Tensor, tl_attr: Tensor, tl_pose: Tensor
                 ) -> Tuple[Tensor, Tensor, Tensor]:
        map_pose, map_invalid = map_enc.pose, map_enc.invalid
        B, A = agent_pose.shape[:2]

        # traffic lights: one token per (step, light), the current step in the WOMD setting
        tl_valid, tl_attr, tl_pose = tl_valid.flatten(1, 2), tl_attr.flatten(1, 2), tl_pose.flatten(1, 2)
        tl_invalid = ~tl_valid
        # The neighbour selections need only poses and masks: on CUDA they run on a side stream
        # while the encoders and the first layers run (_SideStream), each awaited just before use.
        side = _SideStream.fork(agent_pose)
        with side:
            tl_self_knn = self._select(tl_pose, tl_pose, self.k_tl_self, tl_invalid, tl_invalid, self.dist_limit_tl)
            tl_map_knn = self._select(tl_pose, map_pose, self.k_tl_map, map_invalid, tl_invalid, self.dist_limit_tl)
            tl_ready = side.record(*tl_self_knn, *tl_map_knn)
            # agents: distance limit by type; the token mask as PointNet makes it (a token is
            # invalid when every history step is)
            geometry = torch.float64 if agent_pose.dtype == torch.float64 else torch.float32
            # [B, A]; multiply-and-sum, not a matmul, so that autocast never rounds the limits
            agent_limit = (agent_type.to(geometry) * self.dist_limit_agent.to(geometry)).sum(-1)
            select_invalid = ~agent_valid.any(-1)
            mt_pose = torch.cat([map_pose, tl_pose], dim=1)
            mt_invalid = torch.cat([map_invalid, tl_invalid], dim=1)
            agent_self_knn = self._select(agent_pose, agent_pose, self.k_agent_self, select_invalid, select_invalid,
                                          agent_limit)
            agent_mt_knn = self._select(agent_pose, mt_pose, self.k_agent_context, mt_invalid, select_invalid,
                                        agent_limit)
            agent_ready = side.record(mt_pose, *agent_self_knn, *agent_mt_knn)
            all_pose = torch.cat([mt_pose, agent_pose], dim=1)
            all_invalid = torch.cat([mt_invalid, select_invalid], dim=1)
            anchor_knn = self._select(agent_pose, all_pose, self.k_anchor_context, all_invalid, select_invalid,
                                      agent_limit)
            anchor_ready = side.record(all_pose, *anchor_knn)

        # the encoders first (independent of each other): the selections have that long to finish
        tl_emb = self.tl_encoder(tl_attr, invalid=tl_invalid)
        agent_emb, agent_valid, agent_invalid = self.agent_encoder(agent_attr, agent_valid, with_invalid=True)

        side.wait(tl_ready)
        for layer, map_ctx in zip(self.enhance_tl, map_enc.context_tl):
            tl_emb = layer(tl_emb, tl_pose, map_ctx, map_pose, tl_map_knn, self_knn=tl_self_knn, x_invalid=tl_invalid)

        side.wait(agent_ready)
        for layer, map_ctx in zip(self.enhance_agent, map_enc.context_agent):
            ctx = torch.cat([map_ctx, layer.context_norm(tl_emb)], dim=1)
            agent_emb = layer(agent_emb, agent_pose, ctx, mt_pose, agent_mt_knn, self_knn=agent_self_knn,
                              x_invalid=agent_invalid)

        # anchors of each agent attend to all tokens through the agent's neighbours
        x = self.anchors(agent_emb, agent_type.to(agent_emb.dtype), agent_invalid=agent_invalid)  # [B, A, G, D]
        side.wait(anchor_ready)
        for layer, map_ctx in zip(self.anchor_decoder, map_enc.context_anchor):
            ctx = torch.cat([map_ctx, layer.context_norm(tl_emb), layer.context_norm(agent_emb)], dim=1)
            x = layer(x, agent_pose, ctx, all_pose, anchor_knn)  # anchors of padding agents are not zeroed
        side.join()

        head_invalid = agent_invalid[:, :, None]
        conf = self.confidence_head(x, invalid=head_invalid).squeeze(-1)
        pred = self.trajectory_head(x, invalid=head_invalid).reshape(B, A, self.n_anchors, self.n_future_steps,
                                                           self.n_pred_channels)
        return agent_valid, conf[None], pred[None]

    # ------------------------------------------------------------------------------------------
    def _check_map_inputs(self, map_valid, map_attr, map_pose) -> Dict[str, int]:
        dims: Dict[str, int] = {}
        _check("map_valid", map_valid, "bool", ("B", "M", "L"), dims)
        _check("map_attr", map_attr, "float", ("B", "M", "L", self.map_attr_dim), dims)
        _check("map_pose", map_pose, "float", ("B", "M", 3), dims)
        if dims["L"] == 0:
            raise ValueError("map_valid must have at least one node per polyline (got L = 0)")
        self._check_device_dtype(map_valid=map_valid, map_attr=map_attr, map_pose=map_pose)
        return {"B": dims["B"]}

    def _check_step_inputs(self, dims: Dict[str, int], agent_valid, agent_type, agent_attr, agent_pose,
                           tl_valid, tl_attr, tl_pose) -> None:
        dims = dict(dims)
        _check("agent_valid", agent_valid, "bool", ("B", "A", "T"), dims)
        _check("agent_type", agent_type, "bool_or_float", ("B", "A", self.n_agent_types), dims)
        _check("agent_attr", agent_attr, "float", ("B", "A", "T", self.agent_attr_dim), dims)
        _check("agent_pose", agent_pose, "float", ("B", "A", 3), dims)
        _check("tl_valid", tl_valid, "bool", ("B", "S", "L_tl"), dims)
        _check("tl_attr", tl_attr, "float", ("B", "S", "L_tl", self.tl_attr_dim), dims)
        _check("tl_pose", tl_pose, "float", ("B", "S", "L_tl", 3), dims)
        if dims["T"] == 0:
            raise ValueError("agent_valid must have at least one history step (got T = 0)")
        self._check_device_dtype(agent_valid=agent_valid, agent_type=agent_type, agent_attr=agent_attr,
                                 agent_pose=agent_pose, tl_valid=tl_valid, tl_attr=tl_attr, tl_pose=tl_pose)

    def _check_device_dtype(self, **tensors: Tensor) -> None:
        param = self.tl_encoder.linears[0].weight
        autocast = torch.is_autocast_enabled(param.device.type)
        for name, t in tensors.items():
            if t.device != param.device:
                raise ValueError(f"{name} is on {t.device} but the model is on {param.device}")
            if name.endswith("_attr") and t.dtype != param.dtype and not autocast:
                raise TypeError(f"{name} has dtype {t.dtype} but the model's parameters are {param.dtype}: "
                                f"cast the inputs or the model, or run under torch.autocast")


def _check(name: str, t, kind: str, layout: Tuple, dims: Dict[str, int]) -> None:
    """Check one input's type, dtype and shape; named dims are bound on first use across inputs."""
    names = ", ".join(str(d) for d in layout)
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape [{names}], got {type(t).__name__}")
    if kind == "bool" and t.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor (True = valid), got {t.dtype}")
    if kind == "float" and not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if kind == "bool_or_float" and not (t.dtype == torch.bool or t.is_floating_point()):
        raise TypeError(f"{name} must be a bool or floating-point one-hot tensor, got {t.dtype}")
    if t.dim() != len(layout):
        raise ValueError(f"{name} must be [{names}], got {list(t.shape)}")
    for axis, (want, got) in enumerate(zip(layout, t.shape)):
        if isinstance(want, int):
            if got != want:
                raise ValueError(f"{name} must be [{names}] with size {want} on axis {axis}, got {list(t.shape)}")
        elif want in dims and dims[want] != got:
            raise ValueError(f"{name} must be [{names}] with {want} = {dims[want]} (from the earlier "
                             f"arguments), got {list(t.shape)}")
        else:
            dims[want] = got


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["HPTR", "MapEncoding", "AgentAnchors", "count_parameters"]
