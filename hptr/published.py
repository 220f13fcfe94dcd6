"""Published HPTR state dicts <-> ours: an explicit name table, a loader that reports by name, a converter.

The published model (zhejz/HPTR ``SceneCentricRelative``) nests its modules differently from
ours; :func:`name_table` lists every published tensor name next to ours, built from the model's
configuration (layer counts) by the rules below, nothing inferred from the names at load time:

    published                                              ours
    intra_class_encoder.fc_tl.fc_layers.{2i}               tl_encoder.linears.{i}
    intra_class_encoder.point_net_{map,agent}.input_mlp.fc_layers.{0,2}
                                                           {map,agent}_encoder.node_mlp.linears.{0,1}
    intra_class_encoder.point_net_*.mlp_layers.{i}.fc_layers.0
                                                           *_encoder.pool_linears.{i}
    intra_class_encoder.tf_map.{i}.layers.0.*              intra_map.{i}.*
    decoder._decoders.0.tf_reinforce_tl.{i}.layers.0.*     enhance_tl.{i}.*
    decoder._decoders.0.tf_reinforce_agent.{i}.layers.0.*  enhance_agent.{i}.*
    decoder._decoders.0.tf_reinforce_anchor.layers.{i}.*   anchor_decoder.{i}.*
    decoder._decoders.0.anchors.anchors                    anchors.embedding
    decoder._decoders.0.anchors.mlp_anchor                 anchors.combine
    decoder._decoders.0.mlp_head.mlp_conf._decoders.0.fc_layers.{2i}  confidence_head.linears.{i}
    decoder._decoders.0.mlp_head.mlp_pred._decoders.0.fc_layers.{2i}  trajectory_head.linears.{i}

    inside a transformer layer:  norm_src -> self_norm, attn_src -> self_attn, norm1 -> query_norm,
    norm_tgt -> context_norm, attn -> cross_attn, linear1/linear2/norm2 -> ff.linear1/ff.linear2/ff.norm
    (attention parameter names are the same on both sides).

Four published buffers hold the pose-encoding frequencies (``pose_rpe.pe_xy.freqs``,
``pose_rpe.pe_yaw.freqs`` and the same under ``intra_class_encoder.``, one shared module). Our
KNARPE op computes those frequencies itself, so the loader checks that the checkpoint's values
are the ones it computes (a mismatch means a different encoding, an error) and consumes them.

CLI::

    python -m hptr.published convert IN.ckpt OUT.pt [--n-head 4] [--non-strict]

reads IN with ``torch.load(weights_only=True)`` (a plain state dict, or a Lightning checkpoint
whose ``state_dict`` holds the model under ``model.``), reports missing / unexpected / mismatched
keys by name and writes ``{"format", "config", "state_dict"}`` (ours) to OUT; load that with
:func:`load_converted`.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections import OrderedDict
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .model import HPTR

CONVERTED_FORMAT = "hptr-knarpe/1"
ENCODER = "intra_class_encoder"
DECODER = "decoder._decoders.0"
FREQ_BUFFERS = ("pose_rpe.pe_xy.freqs", "pose_rpe.pe_yaw.freqs",
                f"{ENCODER}.pose_rpe.pe_xy.freqs", f"{ENCODER}.pose_rpe.pe_yaw.freqs")
UNUSED_REASON = ("the published anchor self-attention's RPE projection, never used by its forward; "
                 "dropped because the model was built with keep_unused_published_params=False")

Row = Tuple[str, str]


# ----------------------------------------------------------------------------------------------
# the name table
def name_table(config: Mapping[str, object]) -> List[Row]:
    """(published name, our name) for every parameter of ours, from an ``HPTR.config``.

    Published tensors we do not hold (:func:`ignored_published_names`) and the frequency
    buffers (:func:`expected_frequency_buffers`) are not rows.
    """
    rows: List[Row] = []

    def linear(pub: str, ours: str, bias: bool = True) -> None:
        rows.append((f"{pub}.weight", f"{ours}.weight"))
        if bias:
            rows.append((f"{pub}.bias", f"{ours}.bias"))

    def attention(pub: str, ours: str, rpe: bool = True) -> None:
        for p in ("in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias"):
            rows.append((f"{pub}.{p}", f"{ours}.{p}"))
        if rpe:
            linear(f"{pub}.mlp_rpe", f"{ours}.mlp_rpe")

    def mlp(pub: str, ours: str, n_linear: int) -> None:
        for i in range(n_linear):  # the published Sequential interleaves ReLUs: Linear at 0, 2, 4...
            linear(f"{pub}.fc_layers.{2 * i}", f"{ours}.linears.{i}")

    def point_net(pub: str, ours: str) -> None:
        mlp(f"{pub}.input_mlp", f"{ours}.node_mlp", 2)
        for i in range(int(config["n_pointnet_layers"]) - 1):
            linear(f"{pub}.mlp_layers.{i}.fc_layers.0", f"{ours}.pool_linears.{i}")

    def layer(pub: str, ours: str, self_attention: Optional[str]) -> None:
        if self_attention is not None:
            linear(f"{pub}.norm_src", f"{ours}.self_norm")
            keep_rpe = self_attention == "knarpe" or bool(config["keep_unused_published_params"])
            attention(f"{pub}.attn_src", f"{ours}.self_attn", rpe=keep_rpe)
        linear(f"{pub}.norm1", f"{ours}.query_norm")
        linear(f"{pub}.norm_tgt", f"{ours}.context_norm")
        attention(f"{pub}.attn", f"{ours}.cross_attn")
        linear(f"{pub}.linear1", f"{ours}.ff.linear1")
        linear(f"{pub}.linear2", f"{ours}.ff.linear2")
        linear(f"{pub}.norm2", f"{ours}.ff.norm")

    mlp(f"{ENCODER}.fc_tl", "tl_encoder", int(config["n_tl_mlp_layers"]))
    point_net(f"{ENCODER}.point_net_map", "map_encoder")
    point_net(f"{ENCODER}.point_net_agent", "agent_encoder")
    for i in range(int(config["n_intra_map_layers"])):
        layer(f"{ENCODER}.tf_map.{i}.layers.0", f"intra_map.{i}", None)
    for i in range(int(config["n_enhance_tl_layers"])):
        layer(f"{DECODER}.tf_reinforce_tl.{i}.layers.0", f"enhance_tl.{i}", "knarpe")
    for i in range(int(config["n_enhance_agent_layers"])):
        layer(f"{DECODER}.tf_reinforce_agent.{i}.layers.0", f"enhance_agent.{i}", "knarpe")
    rows.append((f"{DECODER}.anchors.anchors", "anchors.embedding"))
    linear(f"{DECODER}.anchors.mlp_anchor", "anchors.combine", bias=False)
    mlp(f"{DECODER}.mlp_head.mlp_pred._decoders.0", "trajectory_head", 3)
    mlp(f"{DECODER}.mlp_head.mlp_conf._decoders.0", "confidence_head", 3)
    for i in range(int(config["n_anchor_layers"])):
        layer(f"{DECODER}.tf_reinforce_anchor.layers.{i}", f"anchor_decoder.{i}", "full")
    return rows


def ignored_published_names(config: Mapping[str, object]) -> Dict[str, str]:
    """Published parameters our model does not hold, with the reason (empty by default)."""
    if config["keep_unused_published_params"]:
        return {}
    return {f"{DECODER}.tf_reinforce_anchor.layers.{i}.attn_src.mlp_rpe.{p}": UNUSED_REASON
            for i in range(int(config["n_anchor_layers"])) for p in ("weight", "bias")}


def expected_frequency_buffers(d_rpe: int) -> Dict[str, Tensor]:
    """The published frequency buffers (each frequency repeated for its cos and sin slot), float32."""
    n_xy, n_yaw = d_rpe // 4, d_rpe // 2
    xy = 1.0 / (1000.0 ** (torch.arange(0, n_xy, 2)[: n_xy // 2].float() / n_xy))
    yaw = torch.arange(0, n_yaw // 2) + 1.0
    values = {"pe_xy": xy.repeat_interleave(2), "pe_yaw": yaw.float().repeat_interleave(2)}
    return {name: values[name.split(".")[-2]] for name in FREQ_BUFFERS}


# ----------------------------------------------------------------------------------------------
# loading and exporting
@dataclasses.dataclass
class LoadReport:
    """What :func:`load_published_state_dict` did, by name.

    loaded: our names that received a tensor. missing: published names the model needs that the
    state dict lacks. unexpected: names in the state dict that the table does not know.
    mismatched: name -> what is wrong (shape, or a frequency buffer with other values).
    ignored: published names consumed without a tensor of ours, with the reason.
    notes: hints about the problems, if any.
    """

    loaded: List[str] = dataclasses.field(default_factory=list)
    missing: List[str] = dataclasses.field(default_factory=list)
    unexpected: List[str] = dataclasses.field(default_factory=list)
    mismatched: Dict[str, str] = dataclasses.field(default_factory=dict)
    ignored: Dict[str, str] = dataclasses.field(default_factory=dict)
    notes: List[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def problems(self) -> str:
        lines = []
        if self.missing:
            lines.append(f"missing ({len(self.missing)}): " + ", ".join(self.missing))
        if self.unexpected:
            lines.append(f"unexpected ({len(self.unexpected)}): " + ", ".join(self.unexpected))
        for name, why in self.mismatched.items():
            lines.append(f"mismatched: {name}: {why}")
        lines += [f"note: {note}" for note in self.notes]
        return "\n".join(lines)


class PublishedStateDictError(ValueError):
    """A published state dict that does not fit the model; ``.report`` has the names."""

    def __init__(self, report: LoadReport) -> None:
        super().__init__("the published state dict does not fit this HPTR configuration:\n" + report.problems())
        self.report = report


def load_published_state_dict(model: HPTR, state_dict: Mapping[str, Tensor], strict: bool = True) -> LoadReport:
    """Copy a published ``SceneCentricRelative`` state dict into ``model``.

    ``state_dict`` is the model's own (names as in the published list, no ``model.`` prefix; see
    :func:`published_model_state` for Lightning checkpoints). With ``strict`` (default) any
    missing, unexpected or mismatched key raises :class:`PublishedStateDictError` listing them
    by name, and nothing is copied; with ``strict=False`` the fitting tensors are copied and the
    :class:`LoadReport` says what was not. The report is returned either way.
    """
    report = LoadReport()
    ours = model.state_dict()
    copies: List[Tuple[str, Tensor]] = []
    known = set()
    for pub, mine in name_table(model.config):
        known.add(pub)
        if pub not in state_dict:
            report.missing.append(pub)
            continue
        t = state_dict[pub]
        if not isinstance(t, Tensor):
            report.mismatched[pub] = f"not a tensor ({type(t).__name__})"
        elif tuple(t.shape) != tuple(ours[mine].shape):
            report.mismatched[pub] = f"shape {list(t.shape)}, expected {list(ours[mine].shape)} for {mine}"
        else:
            copies.append((mine, t))
    for pub, reason in ignored_published_names(model.config).items():
        known.add(pub)
        if pub in state_dict:
            report.ignored[pub] = reason
    for pub, want in expected_frequency_buffers(int(model.config["d_rpe"])).items():
        known.add(pub)
        if pub not in state_dict:
            continue  # a buffer, not needed: the op computes the frequencies
        got = state_dict[pub]
        if not isinstance(got, Tensor) or tuple(got.shape) != tuple(want.shape):
            report.mismatched[pub] = f"expected {want.numel()} pose-encoding frequencies, got " + (
                str(list(got.shape)) if isinstance(got, Tensor) else type(got).__name__)
        elif not torch.allclose(got.detach().cpu().float(), want, rtol=1e-6, atol=0.0):
            report.mismatched[pub] = "pose-encoding frequencies differ from the ones KNARPE computes"
        else:
            report.ignored[pub] = "pose-encoding frequencies: checked equal to the ones the KNARPE op computes"
    report.unexpected = [name for name in state_dict if name not in known]
    if report.missing and state_dict and all(name.startswith("model.") for name in state_dict):
        report.notes.append("every name starts with 'model.': a Lightning state dict; take the model's "
                            "part with published_model_state()")
    if strict and not report.ok:
        raise PublishedStateDictError(report)
    with torch.no_grad():
        for mine, t in copies:
            ours[mine].copy_(t)
            report.loaded.append(mine)
    return report


def to_published_state_dict(model: HPTR) -> "OrderedDict[str, Tensor]":
    """Our parameters under the published names (with the frequency buffers), as CPU-detached clones.

    A model built with ``keep_unused_published_params=False`` exports zeros for the unused anchor
    self-attention RPE projection (the published forward never reads it).
    """
    ours = model.state_dict()
    out: "OrderedDict[str, Tensor]" = OrderedDict()
    for name, value in expected_frequency_buffers(int(model.config["d_rpe"])).items():
        out[name] = value.clone()
    for pub, mine in name_table(model.config):
        out[pub] = ours[mine].detach().cpu().clone()
    D, d_rpe = int(model.config["hidden_dim"]), int(model.config["d_rpe"])
    for pub in ignored_published_names(model.config):
        out[pub] = torch.zeros((2 * D, d_rpe) if pub.endswith("weight") else (2 * D,))
    return out


def published_model_state(checkpoint: Mapping[str, object]) -> Tuple[Dict[str, Tensor], Dict[str, str]]:
    """The model's state dict from a published checkpoint, and what was set aside (name -> reason).

    Accepts the model's state dict itself, or a Lightning checkpoint (``{"state_dict": ...}``
    whose ``WaymoMotion`` module holds the model as ``model.``; its other entries, pre/post-
    processing buffers and metric states, are set aside).
    """
    aside: Dict[str, str] = {}
    sd = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, Mapping) else None
    if not isinstance(sd, Mapping):
        raise TypeError("expected a state dict or a checkpoint with a 'state_dict' entry")
    if sd is not checkpoint:
        for key in checkpoint:
            if key != "state_dict":
                aside[key] = "checkpoint entry other than the state dict"
    if any(name.startswith("model.") for name in sd):
        out = {}
        for name, t in sd.items():
            if name.startswith("model."):
                out[name[len("model."):]] = t
            else:
                aside[name] = "not part of the model (Lightning module: pre/post-processing or metrics)"
        return out, aside
    return dict(sd), aside


def infer_config(state_dict: Mapping[str, Tensor], **overrides) -> Dict[str, object]:
    """HPTR constructor arguments read off a published state dict's shapes.

    Sizes and layer counts come from the shapes; what shapes cannot tell (heads, k's, distance
    limits, the split of the trajectory output into steps x 9 channels) keeps the WOMD defaults
    unless given in ``overrides``.
    """

    def shape(name: str) -> Sequence[int]:
        if name not in state_dict:
            raise KeyError(f"cannot infer the configuration: {name} is missing")
        return tuple(state_dict[name].shape)

    def count(pattern: str) -> int:
        rx = re.compile(pattern)
        return len({m.group(1) for name in state_dict for m in [rx.match(name)] if m})

    n_types, n_anchors, hidden = shape(f"{DECODER}.anchors.anchors")
    n_channels = int(overrides.get("n_pred_channels", 9))
    out_dim = shape(f"{DECODER}.mlp_head.mlp_pred._decoders.0.fc_layers.4.weight")[0]
    anchor_layer = f"{DECODER}.tf_reinforce_anchor.layers.0"
    cfg: Dict[str, object] = dict(
        hidden_dim=hidden,
        d_ff=shape(f"{anchor_layer}.linear1.weight")[0],
        d_rpe=shape(f"{anchor_layer}.attn.mlp_rpe.weight")[1],
        agent_attr_dim=shape(f"{ENCODER}.point_net_agent.input_mlp.fc_layers.0.weight")[1],
        map_attr_dim=shape(f"{ENCODER}.point_net_map.input_mlp.fc_layers.0.weight")[1],
        tl_attr_dim=shape(f"{ENCODER}.fc_tl.fc_layers.0.weight")[1],
        n_pointnet_layers=count(rf"{re.escape(ENCODER)}\.point_net_map\.mlp_layers\.(\d+)\.") + 1,
        n_tl_mlp_layers=count(rf"{re.escape(ENCODER)}\.fc_tl\.fc_layers\.(\d+)\.weight"),
        n_intra_map_layers=count(rf"{re.escape(ENCODER)}\.tf_map\.(\d+)\."),
        n_enhance_tl_layers=count(rf"{re.escape(DECODER)}\.tf_reinforce_tl\.(\d+)\."),
        n_enhance_agent_layers=count(rf"{re.escape(DECODER)}\.tf_reinforce_agent\.(\d+)\."),
        n_anchor_layers=count(rf"{re.escape(DECODER)}\.tf_reinforce_anchor\.layers\.(\d+)\."),
        n_anchors=n_anchors,
        n_agent_types=n_types,
        n_pred_channels=n_channels,
        n_future_steps=out_dim // n_channels,
    )
    if out_dim % n_channels:
        raise ValueError(f"the trajectory head has {out_dim} outputs, not a multiple of {n_channels} channels")
    if n_types != 3 and "dist_limit_agent" not in overrides:
        raise ValueError(f"{n_types} agent types: give dist_limit_agent (one limit per type)")
    cfg.update(overrides)
    return cfg


def load_converted(path: str, **overrides) -> HPTR:
    """Build and load a model from a file written by ``python -m hptr.published convert``."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, Mapping) or blob.get("format") != CONVERTED_FORMAT:
        raise ValueError(f"{path} is not a converted HPTR checkpoint (format {CONVERTED_FORMAT!r})")
    model = HPTR(**{**blob["config"], **overrides})
    model.load_state_dict(blob["state_dict"])
    return model


# ----------------------------------------------------------------------------------------------
# CLI
def _convert(args: argparse.Namespace) -> int:
    try:
        checkpoint = torch.load(args.input, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle refuses non-tensor objects under weights_only=True
        print(f"error: cannot read {args.input} with torch.load(weights_only=True): {exc}\n"
              f"A Lightning checkpoint whose hyper-parameters hold non-tensor objects (omegaconf) cannot be "
              f"read safely; save its state dict alone in the training environment, e.g. "
              f"torch.save(torch.load(ckpt, weights_only=False)['state_dict'], 'state_dict.pt').",
              file=sys.stderr)
        return 2
    state, aside = published_model_state(checkpoint)
    overrides = {"n_head": args.n_head} if args.n_head is not None else {}
    try:
        config = infer_config(state, **overrides)
    except (KeyError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    model = HPTR(**config)
    report = load_published_state_dict(model, state, strict=False)
    for name, why in aside.items():
        print(f"set aside: {name}: {why}")
    for name, why in report.ignored.items():
        print(f"ignored: {name}: {why}")
    if not report.ok:
        print(report.problems(), file=sys.stderr)
        if not args.non_strict:
            print("error: not written (pass --non-strict to write the tensors that fit)", file=sys.stderr)
            return 1
    torch.save({"format": CONVERTED_FORMAT, "config": model.config, "state_dict": model.state_dict()}, args.output)
    print(f"wrote {args.output}: {len(report.loaded)} tensors, {sum(p.numel() for p in model.parameters())} "
          f"parameters")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hptr.published",
                                     description="Convert published HPTR checkpoints to hptr (knarpe) models.")
    sub = parser.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("convert", help="published checkpoint -> {config, state_dict} of hptr.HPTR")
    conv.add_argument("input", help="published checkpoint (.ckpt or state dict .pt)")
    conv.add_argument("output", help="where to write the converted file")
    conv.add_argument("--n-head", type=int, default=None, help="attention heads (not in the shapes; default 4)")
    conv.add_argument("--non-strict", action="store_true", help="write even with missing/unexpected keys")
    args = parser.parse_args(argv)
    return _convert(args)


if __name__ == "__main__":
    sys.exit(main())
