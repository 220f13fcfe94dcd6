"""hptr.HPTR against an independent float64 re-statement of the published forward.

``published_forward`` below restates zhejz/HPTR's ``SceneCentricRelative.forward`` (WOMD setting:
PointNet encoders, intra-map encoder, enhance-TL/agent decoders, anchor decoder, MLP heads) in
plain torch, float64, straight from a published-format state dict: dense relative poses of all
tokens, top-k over distances (+inf for padding), features gathered per pair and projected per
pair, the published mask handling. It never calls hptr or knarpe_kernels. Our model, fp32, loads
the same state dict through ``hptr.load_published_state_dict`` and must agree to 1e-4.

Also here: shapes and padding invariance, no traffic lights, B > 1, and bad inputs.
Run from the repository root: ``python -m pytest tests/test_hptr_model.py``.
"""

from __future__ import annotations

import math
import os
import re
from typing import Dict, Optional, Tuple

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

import hptr
from helpers import fresh_seed, generator, recorded_ops, reference_file, rel_err

REFERENCE_TXT = "hptr_published_state_dict.txt"  # helpers.reference_file finds it

ENC, DEC = "intra_class_encoder", "decoder._decoders.0"
WOMD_DIMS = dict(agent_attr_dim=29, map_attr_dim=38, tl_attr_dim=5)

# A small configuration: hidden 32, 2 heads, 4 future steps, small k's and distance limits so
# that top-k, the distance limits and the "k >= number of tokens" path all matter.
# (With make_inputs' scenes, in each block about a third to a half of the queries have their k-th
# neighbour within the limit, the others lose some to the limit.)
SMALL = dict(hidden_dim=32, n_head=2, n_future_steps=4, k_map=5, k_tl_self=2, k_tl_map=3, k_agent_self=3,
             k_agent_context=5, k_anchor_context=8, dist_limit_map=14.0, dist_limit_tl=16.0,
             dist_limit_agent=(24.0, 9.0, 16.0), backend="reference", **WOMD_DIMS)


# ----------------------------------------------------------------------------------------------
# published-format state dicts and inputs
def reference_shapes(hidden: int = 256, n_future_steps: int = 80) -> Dict[str, Tuple[int, ...]]:
    """Every published name with its shape, scaled from the WOMD listing to ``hidden``.

    All WOMD sizes are multiples of the hidden size 256 (x1/4, x1/2, x1, x2, x3, x4) or the head
    output 80 x 9; the attribute widths, 3 agent types, 6 anchors and the 1 confidence are kept.
    """
    H = hidden
    scale = {64: H // 4, 128: H // 2, 256: H, 512: 2 * H, 768: 3 * H, 1024: 4 * H, 720: n_future_steps * 9}
    shapes = {}
    for line in reference_file(REFERENCE_TXT).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, shape = line.split()
        shapes[name] = tuple(scale.get(int(d), int(d)) for d in shape.split("x"))
    return shapes


def published_frequencies(n: int, theta: Optional[float]) -> Tensor:
    """A published PositionalEmbedding(Rad) ``freqs`` buffer of n entries (float32)."""
    if theta is None:  # yaw: 1, 1, 2, 2, ...
        f = torch.arange(0, n // 2) + 1.0
    else:
        f = 1.0 / (theta ** (torch.arange(0, n, 2)[: n // 2].float() / n))
    return f.float().repeat_interleave(2)


def random_published_state_dict(seed: int, hidden: int = 256, n_future_steps: int = 80) -> Dict[str, Tensor]:
    """Random values under every published name (scaled like a trained model), exact freq buffers."""
    gen = generator(seed)
    out = {}
    for name, shape in reference_shapes(hidden, n_future_steps).items():
        if name.endswith("freqs"):
            out[name] = published_frequencies(shape[0], 1000.0 if "pe_xy" in name else None)
        elif re.search(r"norm\w*\.weight$", name):
            out[name] = 1.0 + 0.1 * torch.randn(shape, generator=gen)
        elif name.endswith("bias"):
            out[name] = 0.1 * torch.randn(shape, generator=gen)
        elif name.endswith("anchors.anchors"):
            out[name] = torch.randn(shape, generator=gen)
        else:
            out[name] = torch.randn(shape, generator=gen) / math.sqrt(shape[-1])
    return out


def make_inputs(seed: int, B: int = 2, A: int = 5, M: int = 12, L: int = 5, T: int = 4, NT: int = 4,
                spread: float = 20.0, dims: Dict[str, int] = WOMD_DIMS) -> Dict[str, Tensor]:
    """Published-format inputs (fp32): padding nodes, polylines, agents, steps and lights."""
    g = generator(seed)

    def pose(*lead):
        xy = (torch.rand(*lead, 2, generator=g) * 2 - 1) * spread
        yaw = (torch.rand(*lead, 1, generator=g) * 2 - 1) * math.pi
        return torch.cat([xy, yaw], dim=-1)

    map_valid = torch.rand(B, M, L, generator=g) < 0.8
    map_valid[:, 0] = False  # a fully padded polyline
    map_valid[:, 1, 1:] = False  # a single-node polyline
    agent_valid = torch.rand(B, A, T, generator=g) < 0.7
    agent_valid[:, 0] = False  # a padding agent
    agent_valid[:, 1] = True
    tl_valid = torch.rand(B, 1, NT, generator=g) < 0.7
    agent_type = F.one_hot(torch.randint(0, 3, (B, A), generator=g), 3).bool()
    return dict(
        agent_valid=agent_valid, agent_type=agent_type,
        agent_attr=torch.randn(B, A, T, dims["agent_attr_dim"], generator=g), agent_pose=pose(B, A),
        map_valid=map_valid, map_attr=torch.randn(B, M, L, dims["map_attr_dim"], generator=g), map_pose=pose(B, M),
        tl_valid=tl_valid, tl_attr=torch.randn(B, 1, NT, dims["tl_attr_dim"], generator=g), tl_pose=pose(B, 1, NT),
    )


STEP_KEYS = ("agent_valid", "agent_type", "agent_attr", "agent_pose", "tl_valid", "tl_attr", "tl_pose")
MAP_KEYS = ("map_valid", "map_attr", "map_pose")


def small_model(seed: int, **overrides) -> hptr.HPTR:
    cfg = {**SMALL, **overrides}
    model = hptr.HPTR(**cfg).eval()
    hptr.load_published_state_dict(model, random_published_state_dict(seed, cfg["hidden_dim"], cfg["n_future_steps"]))
    return model


# ----------------------------------------------------------------------------------------------
# the independent re-statement of the published forward (float64, plain torch)
def published_forward(sd: Dict[str, Tensor], inputs: Dict[str, Tensor], cfg: dict) -> Tuple[Tensor, Tensor, Tensor]:
    P = {k: v.double() for k, v in sd.items()}
    X = {k: (v.double() if v.is_floating_point() else v) for k, v in inputs.items()}
    H = cfg["n_head"]
    inf = math.inf

    def linear(x, name, bias=True):
        y = x @ P[f"{name}.weight"].T
        return y + P[f"{name}.bias"] if bias else y

    def norm(x, name):
        return F.layer_norm(x, x.shape[-1:], P[f"{name}.weight"], P[f"{name}.bias"], eps=1e-5)

    def mlp(x, name, n, valid=None, fill=0.0, end_relu=True):
        # published MLP: Linear (ReLU Linear)*; padding rows filled; then the end ReLU
        for i in range(n):
            x = linear(x, f"{name}.fc_layers.{2 * i}")
            if i < n - 1:
                x = x.relu()
        if valid is not None:
            x = x.masked_fill(~valid[..., None], fill)
        return x.relu() if end_relu else x

    def point_net(x, valid, name):
        x = mlp(x, f"{name}.input_mlp", 2, valid)
        i = 0
        while f"{name}.mlp_layers.{i}.fc_layers.0.weight" in P:
            f = mlp(x, f"{name}.mlp_layers.{i}", 1, valid, fill=-inf)
            x = torch.cat([f, f.amax(dim=2, keepdim=True).expand_as(f)], dim=-1)
            i += 1
        emb = x.masked_fill(~valid[..., None], -inf).amax(dim=2)
        emb_valid = valid.any(-1)
        return emb.masked_fill(~emb_valid[..., None], 0.0), emb_valid

    def relative_poses(pose, invalid):
        # rel[b, i, j] = pose j in the frame of token i; dist +inf where i or j is padding
        d = pose[:, None, :, :2] - pose[:, :, None, :2]
        c, s = pose[:, :, None, 2].cos(), pose[:, :, None, 2].sin()
        rel = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                           pose[:, None, :, 2] - pose[:, :, None, 2]], dim=-1)
        dist = rel[..., :2].norm(dim=-1).masked_fill(invalid[:, None, :] | invalid[:, :, None], inf)
        return rel, dist

    def select(tgt_invalid, rel, dist, k, limit):
        B, M, N = dist.shape
        if 0 < k < N:
            d_k, idx = dist.topk(k, dim=-1, largest=False, sorted=False)
            inv = torch.gather(tgt_invalid[:, None, :].expand(B, M, N), 2, idx)
            r = torch.gather(rel, 2, idx[..., None].expand(B, M, k, 3))
        else:
            d_k, idx, inv, r = dist, None, tgt_invalid[:, None, :].expand(B, M, N), rel
        return idx, inv | (d_k > limit), encode(r)

    def encode(r):
        def pe(x, freqs):
            a = x[..., None] * freqs
            return torch.cat([a[..., 0::2].cos(), a[..., 1::2].sin()], dim=-1)

        return torch.cat([pe(r[..., 0], P["pose_rpe.pe_xy.freqs"]), pe(r[..., 1], P["pose_rpe.pe_xy.freqs"]),
                          pe(r[..., 2], P["pose_rpe.pe_yaw.freqs"])], dim=-1)

    def gather(x, idx, M):
        B, N, D = x.shape
        if idx is None:
            return x[:, None].expand(B, M, N, D)
        K = idx.shape[-1]
        return torch.gather(x[:, None].expand(B, M, N, D), 2, idx[..., None].expand(B, M, K, D))

    def attention(name, src, tgt=None, tgt_mask=None, rpe=None):
        W, b = P[f"{name}.in_proj_weight"], P[f"{name}.in_proj_bias"]
        n, S, D = src.shape
        dh = D // H
        if tgt is None:  # plain self-attention among the S tokens (no RPE)
            q, k, v = (src @ W.T + b).reshape(n, S, 3, H, dh).unbind(2)
            logits = torch.einsum("nshd,nthd->nhst", q, k) / math.sqrt(dh)
            if tgt_mask is not None:
                logits = logits.masked_fill(tgt_mask[:, None, None, :], -inf)
            z = torch.einsum("nhst,nthd->nshd", logits.softmax(-1), v).reshape(n, S, D)
            return z @ P[f"{name}.out_proj_weight"].T + P[f"{name}.out_proj_bias"]
        K = tgt.shape[2]
        q = (src @ W[:D].T + b[:D]).reshape(n, S, H, dh)
        k, v = (tgt @ W[D:].T + b[D:]).chunk(2, dim=-1)
        rk, rv = linear(rpe, f"{name}.mlp_rpe").chunk(2, dim=-1)
        k, v = (k + rk).reshape(n, S, K, H, dh), (v + rv).reshape(n, S, K, H, dh)
        none_valid = tgt_mask.all(-1)  # [n, S]
        mask = tgt_mask & ~none_valid[..., None]
        logits = torch.einsum("nshd,nskhd->nshk", q, k).masked_fill(mask[:, :, None, :], -inf)
        z = torch.einsum("nshk,nskhd->nshd", (logits / math.sqrt(dh)).softmax(-1), v).reshape(n, S, D)
        out = z @ P[f"{name}.out_proj_weight"].T + P[f"{name}.out_proj_bias"]
        return out.masked_fill(none_valid[..., None], 0.0)

    def layer(name, src, src_mask, tgt, tgt_mask, rpe, dec_tgt=None, dec_mask=None, dec_rpe=None, has_self=False):
        if has_self:
            s = norm(src, f"{name}.norm_src")
            if dec_tgt is None:
                s = attention(f"{name}.attn_src", s, tgt_mask=src_mask)
            else:
                s = attention(f"{name}.attn_src", s, norm(dec_tgt, f"{name}.norm_src"), dec_mask, dec_rpe)
            src = src + s
        src = src + attention(f"{name}.attn", norm(src, f"{name}.norm1"), norm(tgt, f"{name}.norm_tgt"), tgt_mask, rpe)
        src = src + linear(linear(norm(src, f"{name}.norm2"), f"{name}.linear1").relu(), f"{name}.linear2")
        if src_mask is not None:
            src = src.masked_fill(src_mask[..., None], 0.0)
        return src

    # --- SceneCentricRelative.forward
    limits = cfg["dist_limit_agent"]
    dist_limit_agent = sum(X["agent_type"][:, :, i].double() * limits[i] for i in range(len(limits)))[..., None]
    tl_valid, tl_attr, tl_pose = X["tl_valid"].flatten(1, 2), X["tl_attr"].flatten(1, 2), X["tl_pose"].flatten(1, 2)
    n_map, n_tl, n_agent = X["map_valid"].shape[1], tl_valid.shape[1], X["agent_valid"].shape[1]
    emb_invalid = ~torch.cat([X["map_valid"].any(-1), tl_valid, X["agent_valid"].any(-1)], dim=1)
    rel, dist = relative_poses(torch.cat([X["map_pose"], tl_pose, X["agent_pose"]], dim=1), emb_invalid)
    sm, st, sa = slice(0, n_map), slice(n_map, n_map + n_tl), slice(n_map + n_tl, None)
    smt = slice(0, n_map + n_tl)

    map_emb, map_valid = point_net(X["map_attr"], X["map_valid"], f"{ENC}.point_net_map")
    idx, inv, rpe = select(~map_valid, rel[:, sm, sm], dist[:, sm, sm], cfg["k_map"], cfg["dist_limit_map"])
    i = 0
    while f"{ENC}.tf_map.{i}.layers.0.norm1.weight" in P:
        map_emb = layer(f"{ENC}.tf_map.{i}.layers.0", map_emb, ~map_valid, gather(map_emb, idx, n_map), inv, rpe)
        i += 1
    tl_emb = mlp(tl_attr, f"{ENC}.fc_tl", 3, tl_valid)
    agent_emb, agent_valid = point_net(X["agent_attr"], X["agent_valid"], f"{ENC}.point_net_agent")

    tl_self = select(emb_invalid[:, st], rel[:, st, st], dist[:, st, st], cfg["k_tl_self"], cfg["dist_limit_tl"])
    tl_map = select(emb_invalid[:, sm], rel[:, st, sm], dist[:, st, sm], cfg["k_tl_map"], cfg["dist_limit_tl"])
    ag_self = select(emb_invalid[:, sa], rel[:, sa, sa], dist[:, sa, sa], cfg["k_agent_self"], dist_limit_agent)
    ag_mt = select(emb_invalid[:, smt], rel[:, sa, smt], dist[:, sa, smt], cfg["k_agent_context"], dist_limit_agent)
    ag_all = select(emb_invalid, rel[:, sa], dist[:, sa], cfg["k_anchor_context"], dist_limit_agent)

    tgt = gather(map_emb, tl_map[0], n_tl)
    for i in range(2):
        tl_emb = layer(f"{DEC}.tf_reinforce_tl.{i}.layers.0", tl_emb, ~tl_valid, tgt, tl_map[1], tl_map[2],
                       gather(tl_emb, tl_self[0], n_tl), tl_self[1], tl_self[2], has_self=True)
    tgt = gather(torch.cat([map_emb, tl_emb], dim=1), ag_mt[0], n_agent)
    for i in range(2):
        agent_emb = layer(f"{DEC}.tf_reinforce_agent.{i}.layers.0", agent_emb, ~agent_valid, tgt, ag_mt[1], ag_mt[2],
                          gather(agent_emb, ag_self[0], n_agent), ag_self[1], ag_self[2], has_self=True)

    anchors = P[f"{DEC}.anchors.anchors"]
    G, D = anchors.shape[1], anchors.shape[2]
    B = agent_emb.shape[0]
    a_type = X["agent_type"].flatten(0, 1).double()
    a_valid = agent_valid.flatten(0, 1)
    picked = (anchors[None] * a_type[:, :, None, None]).sum(1)  # [B*A, G, D]
    x = torch.cat([agent_emb.flatten(0, 1)[:, None].expand(-1, G, -1), picked], dim=-1)
    x = linear(x, f"{DEC}.anchors.mlp_anchor", bias=False).masked_fill(~a_valid[:, None, None], 0.0)
    ctx = gather(torch.cat([map_emb, tl_emb, agent_emb], dim=1), ag_all[0], n_agent)
    ctx = ctx.flatten(0, 1)[:, None].expand(-1, G, -1, -1)
    ctx_mask = ag_all[1].flatten(0, 1)[:, None].expand(-1, G, -1)
    ctx_rpe = ag_all[2].flatten(0, 1)[:, None].expand(-1, G, -1, -1)
    i = 0
    while f"{DEC}.tf_reinforce_anchor.layers.{i}.norm1.weight" in P:
        x = layer(f"{DEC}.tf_reinforce_anchor.layers.{i}", x, None, ctx, ctx_mask, ctx_rpe, has_self=True)
        i += 1
    emb = x.reshape(B, n_agent, G, D)
    head_valid = agent_valid[..., None]
    pred = mlp(emb, f"{DEC}.mlp_head.mlp_pred._decoders.0", 3, head_valid, end_relu=False)
    conf = mlp(emb, f"{DEC}.mlp_head.mlp_conf._decoders.0", 3, head_valid, end_relu=False).squeeze(-1)
    return agent_valid, conf[None], pred.reshape(B, n_agent, G, cfg["n_future_steps"], 9)[None]


# ----------------------------------------------------------------------------------------------
# equivalence
@pytest.mark.parametrize("case", ["small_k", "k_exceeds_tokens", "womd_size"])
def test_matches_published_forward(case):
    seed = fresh_seed()
    if case == "womd_size":  # the full WOMD sizes and k's, a tiny scene (every k >= its token count)
        cfg = {**hptr.HPTR().config, "backend": "reference"}
        inputs = make_inputs(seed, B=1, A=3, M=6, L=3, T=2, NT=2, spread=200.0)
    elif case == "k_exceeds_tokens":
        cfg = {**SMALL, "k_map": 40, "k_tl_self": 40, "k_tl_map": 40, "k_agent_self": 40, "k_agent_context": 40,
               "k_anchor_context": 40}
        inputs = make_inputs(seed)
    else:
        cfg = dict(SMALL)
        inputs = make_inputs(seed)
    model = hptr.HPTR(**cfg).eval()
    cfg = model.config
    sd = random_published_state_dict(seed, cfg["hidden_dim"], cfg["n_future_steps"])
    report = hptr.load_published_state_dict(model, sd)
    assert report.ok and not report.unexpected, report.problems()
    with torch.no_grad():
        valid, conf, pred = model(**inputs)
    valid_ref, conf_ref, pred_ref = published_forward(sd, inputs, cfg)
    assert torch.equal(valid, valid_ref)
    assert conf.dtype == torch.float32 and conf.shape == conf_ref.shape, (conf.shape, conf_ref.shape)
    assert pred.shape == pred_ref.shape, (pred.shape, pred_ref.shape)
    assert torch.isfinite(conf).all() and torch.isfinite(pred).all()
    assert conf_ref.abs().max() > 0 and pred_ref.abs().max() > 0
    assert rel_err(conf, conf_ref) <= 1e-4, f"conf rel err {rel_err(conf, conf_ref):.2e} (seed {seed})"
    assert rel_err(pred, pred_ref) <= 1e-4, f"pred rel err {rel_err(pred, pred_ref):.2e} (seed {seed})"


def test_dist_limits_and_topk_matter():
    """The small configuration's k's and limits change the result (the equivalence test bites)."""
    seed = fresh_seed()
    inputs = make_inputs(seed)
    sd = random_published_state_dict(seed, 32, 4)
    outs = []
    no_limits = {"dist_limit_map": 1e4, "dist_limit_tl": 1e4, "dist_limit_agent": (1e4, 1e4, 1e4)}
    for overrides in ({}, no_limits, {**no_limits, "k_map": 40, "k_anchor_context": 40}):
        model = hptr.HPTR(**{**SMALL, **overrides}).eval()
        hptr.load_published_state_dict(model, sd)
        with torch.no_grad():
            outs.append(model(**inputs)[2])
    assert rel_err(outs[1], outs[0]) > 1e-3, f"distance limits had no effect (seed {seed})"
    assert rel_err(outs[2], outs[1]) > 1e-3, f"k had no effect (seed {seed})"


# ----------------------------------------------------------------------------------------------
# shapes and padding
def test_output_shapes_and_padding_agents_are_zero():
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed, B=3, A=6)
    with torch.no_grad():
        valid, conf, pred = model(**inputs)
    assert valid.shape == (3, 6) and valid.dtype == torch.bool
    assert conf.shape == (1, 3, 6, 6)
    assert pred.shape == (1, 3, 6, 6, 4, 9)
    assert torch.equal(valid, inputs["agent_valid"].any(-1))
    assert not valid[:, 0].any()
    assert (conf[:, ~valid] == 0).all() and (pred[:, ~valid] == 0).all()


def _pad(inputs: Dict[str, Tensor], extra_agents=2, extra_map=3, extra_tl=2, seed=0) -> Dict[str, Tensor]:
    """The same scene with padding tokens (random features and poses, marked invalid) appended."""
    g = generator(seed)
    out = dict(inputs)

    def grow(name, n, axis, fill_valid=False):
        t = inputs[name]
        shape = list(t.shape)
        shape[axis] = n
        if t.dtype == torch.bool:
            add = torch.full(shape, fill_valid)
        else:
            add = torch.randn(shape, generator=g) * 30
        out[name] = torch.cat([t, add], dim=axis)

    for name in ("agent_valid", "agent_type", "agent_attr", "agent_pose"):
        grow(name, extra_agents, 1, fill_valid=(name == "agent_type"))
    for name in MAP_KEYS:
        grow(name, extra_map, 1)
    for name in ("tl_valid", "tl_attr", "tl_pose"):
        grow(name, extra_tl, 2)
    return out


def test_padding_tokens_change_nothing():
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed)
    padded = _pad(inputs, seed=seed)
    with torch.no_grad():
        _, conf, pred = model(**inputs)
        valid_p, conf_p, pred_p = model(**padded)
    A = inputs["agent_valid"].shape[1]
    assert not valid_p[:, A:].any()
    assert rel_err(conf_p[:, :, :A], conf) <= 1e-5, f"seed {seed}"
    assert rel_err(pred_p[:, :, :A], pred) <= 1e-5, f"seed {seed}"
    assert (pred_p[:, :, A:] == 0).all()


def test_no_traffic_lights_equals_all_lights_invalid():
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed)
    B = inputs["tl_valid"].shape[0]
    empty = dict(inputs, tl_valid=torch.zeros(B, 1, 0, dtype=torch.bool), tl_attr=torch.zeros(B, 1, 0, 5),
                 tl_pose=torch.zeros(B, 1, 0, 3))
    dark = dict(inputs, tl_valid=torch.zeros_like(inputs["tl_valid"]))
    with torch.no_grad():
        _, conf_e, pred_e = model(**empty)
        _, conf_d, pred_d = model(**dark)
    assert pred_e.shape == pred_d.shape
    assert torch.isfinite(pred_e).all()
    assert rel_err(conf_e, conf_d) <= 1e-5 and rel_err(pred_e, pred_d) <= 1e-5, f"seed {seed}"
    # and the published re-statement agrees on the empty scene
    sd = random_published_state_dict(seed, 32, 4)
    hptr.load_published_state_dict(model, sd)
    with torch.no_grad():
        _, conf, pred = model(**empty)
    _, conf_ref, pred_ref = published_forward(sd, empty, model.config)
    assert rel_err(conf, conf_ref) <= 1e-4 and rel_err(pred, pred_ref) <= 1e-4, f"seed {seed}"


def test_batch_equals_scenes_one_by_one():
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed, B=3)
    with torch.no_grad():
        _, conf, pred = model(**inputs)
        for b in range(3):
            _, conf_b, pred_b = model(**{k: v[b:b + 1] for k, v in inputs.items()})
            assert rel_err(conf_b, conf[:, b:b + 1]) <= 1e-5 and rel_err(pred_b, pred[:, b:b + 1]) <= 1e-5


def test_float_agent_type_and_train_mode_run():
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed)
    with torch.no_grad():
        ref = model(**inputs)[2]
        out = model(**dict(inputs, agent_type=inputs["agent_type"].float()))[2]
    assert rel_err(out, ref) <= 1e-6
    model.train()
    _, conf, pred = model(**inputs)
    (conf.sum() + pred.sum()).backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    # the carried, unused published parameters are frozen and get no gradient
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert frozen and all(re.fullmatch(r"anchor_decoder\.\d+\.self_attn\.mlp_rpe\.(weight|bias)", n) for n in frozen)


def test_autocast_linears_cast_their_weights_once_and_see_inplace_updates():
    """hptr's Linear gives autocast's result bit for bit, makes no weight cast once warm (in a
    fresh autocast context too), recasts after an in-place update, and trains through autocast."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from hptr.layers import Linear
    from knarpe_kernels.derived import clear_cache

    seed = fresh_seed()
    g = generator(seed)
    ours, plain = Linear(48, 40), torch.nn.Linear(48, 40)
    plain.load_state_dict(ours.state_dict())
    x = torch.randn(7, 48, generator=g)
    casts = []

    class WeightCasts(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.__name__.startswith("_to_copy") and any(args[0] is p for p in ours.parameters()):
                casts.append(func)
            return func(*args, **(kwargs or {}))

    def both():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return ours(x), plain(x)

    with torch.no_grad():
        a, b = both()
        assert a.dtype == torch.bfloat16 and torch.equal(a, b), f"seed {seed}"
        with WeightCasts():
            both()
        assert not casts
        ours.weight.mul_(1.5)
        plain.weight.mul_(1.5)
        a, b = both()
        assert torch.equal(a, b), f"seed {seed}"
        clear_cache()  # frees the kept casts: the next call makes them again, once
        with WeightCasts():
            a, b = both()
            both()
        assert len(casts) == 2 and torch.equal(a, b)
    a, b = both()  # autograd records the call: autocast's own casts, gradients as nn.Linear's
    a.float().sum().backward()
    b.float().sum().backward()
    assert torch.equal(ours.weight.grad, plain.weight.grad) and torch.equal(ours.bias.grad, plain.bias.grad)


def _training_step_under_autocast(model, inputs, seed):
    """Outputs and parameter gradients of one bf16-autocast training forward + backward."""
    model.zero_grad(set_to_none=True)
    g = generator(seed)
    device = inputs["map_attr"].device
    with torch.autocast(device.type, dtype=torch.bfloat16):
        valid, conf, pred = model(**inputs)
    weights = (torch.randn(conf.shape, generator=g).to(device), torch.randn(pred.shape, generator=g).to(device))
    ((conf.float() * weights[0]).sum() + (pred.float() * weights[1]).sum()).backward()
    return (conf, pred), {n: p.grad for n, p in model.named_parameters()}


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_training_under_autocast_casts_the_weights_in_one_batch(device, monkeypatch):
    """A training forward under autocast casts the linear weights once, in one batched cast, and
    their gradients back in one: the same outputs and gradients bit for bit as autocast's cast per
    call (None where a parameter gets no gradient), with ~2 casts per linear parameter fewer."""
    from hptr import layers

    seed = fresh_seed()
    model = small_model(seed, dropout=0.0).train().to(device)  # no masks: the runs agree bit for bit
    inputs = {k: v.to(device) for k, v in make_inputs(seed + 1).items()}
    batched = layers.batched_cast_parameters(model)
    assert batched
    census = {}
    for on in (False, True):
        monkeypatch.setattr(layers, "BATCHED_TRAINING_CASTS", on)
        with recorded_ops() as ops:
            census[on] = _training_step_under_autocast(model, inputs, seed + 2), ops.names
    ((out_off, grads_off), names_off), ((out_on, grads_on), names_on) = census[False], census[True]
    for a, b in zip(out_off, out_on):
        assert a.dtype == torch.bfloat16 and torch.equal(a, b), f"seed {seed}"
    for name, g_off in grads_off.items():
        g_on = grads_on[name]
        assert (g_off is None) == (g_on is None), f"{name}: gradient present in one run only (seed {seed})"
        if g_off is not None:  # on CUDA the KNARPE backward's atomics sum in another order per run
            same = torch.equal(g_off, g_on) if device == "cpu" else rel_err(g_on, g_off) <= 1e-2  # (bf16)
            assert g_on.dtype == torch.float32 and same, f"{name} (seed {seed})"
    casts_off, casts_on = names_off.count("_to_copy"), names_on.count("_to_copy")
    assert casts_off - casts_on >= 2 * len(batched) - 4, (casts_off, casts_on, len(batched))
    assert names_on.count("cat") == names_off.count("cat") + 2  # the batched cast and its backward


def test_batched_training_casts_stay_out_of_inference_and_fp32(monkeypatch):
    """With the switch on: no batched cast without autocast or without grad; frozen parameters
    are left to autocast. None with the switch off (HPTR_BATCHED_TRAINING_CASTS=0; on by default
    since session 48's GPU run)."""
    from hptr import layers

    seed = fresh_seed()
    model = small_model(seed).train()
    inputs = make_inputs(seed + 1)
    assert layers.BATCHED_TRAINING_CASTS == (os.environ.get("HPTR_BATCHED_TRAINING_CASTS", "1") != "0")
    monkeypatch.setattr(layers, "BATCHED_TRAINING_CASTS", True)
    calls = []
    real = layers._BatchedCast.apply
    monkeypatch.setattr(layers._BatchedCast, "apply", lambda *a: calls.append(len(a) - 1) or real(*a))
    model(**inputs)  # fp32
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        model(**inputs)
    assert calls == []
    frozen = model.tl_encoder.linears[0].weight.requires_grad_(False)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        model(**inputs)
    assert calls == [len([p for p in layers.batched_cast_parameters(model) if p.requires_grad])]
    assert frozen.grad is None
    monkeypatch.setattr(layers, "BATCHED_TRAINING_CASTS", False)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        model(**inputs)
    assert len(calls) == 1


def test_autocast_layer_norm_stays_in_16_bits_in_inference():
    """hptr's LayerNorm under autocast normalises a bf16 input in bf16 (fp32 inside) with one
    launch, within a bf16 rounding of the fp32 norm, sees in-place gamma updates, and in
    training is nn.LayerNorm under autocast (values and gradients)."""
    from hptr.layers import LayerNorm

    seed = fresh_seed()
    g = generator(seed)
    ours, plain = LayerNorm(48), torch.nn.LayerNorm(48)
    with torch.no_grad():
        ours.weight.copy_(1 + 0.3 * torch.randn(48, generator=g))
        ours.bias.copy_(0.3 * torch.randn(48, generator=g))
    plain.load_state_dict(ours.state_dict())
    x = (3 * torch.randn(7, 48, generator=g) + 1).bfloat16()
    recorder = recorded_ops()
    ops = recorder.names

    def fp32_norm():
        return F.layer_norm(x.float(), (48,), ours.weight, ours.bias, ours.eps)

    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = ours(x)
        assert out.dtype == torch.bfloat16
        assert rel_err(out, fp32_norm()) <= 1e-2, f"seed {seed}"
        with recorder:
            ours(x)
        assert [op for op in ops if op not in ("empty", "view")] == ["native_layer_norm"], ops
        ours.weight.mul_(-2.0)
        assert rel_err(ours(x), fp32_norm()) <= 1e-2, f"seed {seed}"
        plain.weight.mul_(-2.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a, b = ours(x), plain(x)
    assert torch.equal(a, b)
    a.float().sum().backward()
    b.float().sum().backward()
    assert torch.equal(ours.weight.grad, plain.weight.grad) and torch.equal(ours.bias.grad, plain.bias.grad)


@pytest.mark.skipif(os.environ.get("TRITON_INTERPRET") != "1" and not torch.cuda.is_available(),
                    reason="the Triton backend needs a GPU or TRITON_INTERPRET=1 (scripts/test.sh sets it)")
def test_triton_backend_gives_the_reference_predictions():
    """The whole model on the Triton kernels (interpreter in CI) predicts what the reference does."""
    pytest.importorskip("triton")
    seed = fresh_seed()
    inputs = make_inputs(seed)
    ref = hptr.HPTR(**SMALL).eval()
    fast = hptr.HPTR(**{**SMALL, "backend": "triton"}).eval()
    fast.load_state_dict(ref.state_dict())
    with torch.no_grad():
        valid_r, conf_r, pred_r = ref(**inputs)
        valid_t, conf_t, pred_t = fast(**inputs)
    assert torch.equal(valid_t, valid_r)
    assert rel_err(conf_t, conf_r) <= 1e-4, f"conf rel err {rel_err(conf_t, conf_r):.2e} (seed {seed})"
    assert rel_err(pred_t, pred_r) <= 1e-4, f"pred rel err {rel_err(pred_t, pred_r):.2e} (seed {seed})"


def test_backend_reaches_every_attention():
    model = hptr.HPTR(**{**SMALL, "backend": "triton"})
    from knarpe_kernels import KnarpeAttention

    attns = [m for m in model.modules() if isinstance(m, KnarpeAttention)]
    assert len(attns) == 6 + 2 * 2 + 2 * 2 + 2
    assert all(m.backend == "triton" for m in attns)
    with pytest.raises(ValueError, match="backend"):
        hptr.HPTR(backend="cuda")


# ----------------------------------------------------------------------------------------------
# bad inputs
@pytest.mark.parametrize("name, bad, exc", [
    ("agent_valid", lambda x: x.float(), TypeError),
    ("map_valid", lambda x: x.int(), TypeError),
    ("agent_attr", lambda x: x[..., :-1], ValueError),
    ("map_attr", lambda x: x[:, :, :-1], ValueError),
    ("map_pose", lambda x: x[..., :2], ValueError),
    ("agent_pose", lambda x: x[:1], ValueError),
    ("agent_type", lambda x: x[..., :2], ValueError),
    ("agent_type", lambda x: x.long(), TypeError),
    ("tl_attr", lambda x: x.double(), TypeError),
    ("tl_pose", lambda x: x[:, 0], ValueError),
    ("tl_valid", lambda x: x.numpy(), TypeError),
    ("agent_attr", lambda x: x.long(), TypeError),
])
def test_bad_inputs_name_the_argument(name, bad, exc):
    model = hptr.HPTR(**SMALL).eval()
    inputs = make_inputs(0)
    inputs[name] = bad(inputs[name])
    with pytest.raises(exc, match=name):
        model(**inputs)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="k_map"):
        hptr.HPTR(**{**SMALL, "k_map": 0})
    with pytest.raises(ValueError, match="dist_limit_agent"):
        hptr.HPTR(**{**SMALL, "dist_limit_agent": (1.0, 2.0)})


def test_feed_forward_accumulates_into_its_input():
    """FeedForward(accumulate=True) in inference: two GEMMs write x + FF(x) into x (no add, b2
    on a column of ones), the values of the plain path (fp32; bf16 under autocast); training,
    autograd and a strided input keep the plain path and leave x alone."""
    from hptr.layers import FeedForward

    recorder = recorded_ops()
    ops = recorder.names

    g = torch.Generator().manual_seed(fresh_seed())
    ff = FeedForward(32, 72, dropout=0.1).eval()
    with torch.no_grad():
        for p in ff.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)
    x = torch.randn(3, 5, 32, generator=g)
    with torch.no_grad():
        want = ff(x)
        tmp = x.clone()
        with recorder:
            got = ff(tmp, accumulate=True)
        assert got.data_ptr() == tmp.data_ptr() and "add" not in ops and ops.count("addmm_") == 1, ops
        assert rel_err(got, want) <= 1e-6
        with torch.autocast("cpu", dtype=torch.bfloat16):
            x16 = x.bfloat16()
            want16 = ff(x16)
            got16 = ff(x16.clone(), accumulate=True)
        assert got16.dtype == torch.bfloat16 and rel_err(got16, want16) <= 1e-2
        strided = x.transpose(0, 1).contiguous().transpose(0, 1)
        before = strided.clone()
        ops.clear()
        with recorder:
            out = ff(strided, accumulate=True)
        assert "add" in ops and torch.equal(strided, before) and rel_err(out, want) <= 1e-6
    ff.train()
    with torch.no_grad():
        before = x.clone()
        ff(x, accumulate=True)  # active dropout: the plain path
        assert torch.equal(x, before)
    ff.eval()
    xg = x.clone().requires_grad_()
    out = ff(xg, accumulate=True)  # autograd: the plain path
    out.sum().backward()
    assert xg.grad is not None and torch.equal(xg.detach(), x)


def test_linear_relu_is_relu_of_the_layer():
    """hptr.layers.linear_relu: one GEMM with the ReLU in its epilogue in inference, the same
    values as relu(layer(x)) (fp32; bf16 under autocast, the weights cast once); the plain path
    with autograd, hooks, a subclass, no bias, rows not a multiple of 16 bytes or a strided input."""
    from hptr.layers import Linear, linear_relu

    recorder = recorded_ops()
    ops = recorder.names

    g = torch.Generator().manual_seed(fresh_seed())
    layer = Linear(24, 40)
    x = torch.randn(3, 5, 24, generator=g)
    with torch.no_grad():
        want = F.relu(layer(x))
        with recorder:
            got = linear_relu(layer, x)
        assert "_addmm_activation" in ops and "relu" not in ops, ops
        assert got.shape == want.shape and torch.allclose(got, want, rtol=1e-6, atol=1e-6)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            want16 = F.relu(layer(x))
            got16 = linear_relu(layer, x)
        assert got16.dtype == torch.bfloat16 and rel_err(got16, want16) <= 1e-2
    ops.clear()
    with recorder:
        out = linear_relu(layer, x.requires_grad_())  # training: autograd's own ops
    assert "relu" in ops and "_addmm_activation" not in ops
    out.sum().backward()
    assert x.grad is not None
    no_bias, hooked = Linear(24, 40, bias=False), Linear(24, 40)
    hooked.register_forward_hook(lambda m, i, o: o * 2)
    with torch.no_grad():
        assert torch.equal(linear_relu(no_bias, x), F.relu(no_bias(x)))
        assert torch.equal(linear_relu(hooked, x), F.relu(hooked(x)))  # the hook still runs
        # rows not a multiple of 16 bytes (WOMD's 29 agent attributes) or a strided input: the
        # plain GEMM and ReLU, not the epilogue path
        odd = Linear(29, 40)
        x_odd = torch.randn(7, 29, generator=g)
        x_strided = torch.randn(24, 7, generator=g).t()
        for lin, inp in ((odd, x_odd), (layer, x_strided)):
            ops.clear()
            with recorder:
                got = linear_relu(lin, inp)
            assert "_addmm_activation" not in ops and "relu" in ops, ops
            assert torch.equal(got, F.relu(lin(inp)))


def test_side_stream_is_in_line_off_cuda():
    """On the CPU (and under torch.compile, or switched off) the selections' side stream is a
    no-op: the same calls in the same order."""
    side = hptr.model._SideStream.fork(torch.zeros(2))
    with side:
        t = torch.zeros(3)
    assert side.side is None and side.record(t) is None
    side.wait(None)
    side.join()


class _MadeInside(torch.overrides.TorchFunctionMode):
    """Collects the ids of the tensors torch functions return while it is active."""

    def __init__(self, made):
        super().__init__()
        self.made = made

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in (out if isinstance(out, (tuple, list)) else (out,)):
            if isinstance(t, torch.Tensor):
                self.made.add(id(t))
        return out


class _RecordingSideStream(hptr.model._SideStream):
    """A CPU stand-in for the CUDA side stream that logs what the step asks of it, and which
    tensors its block made (those the main stream may read only once recorded and awaited)."""

    def __init__(self, log):
        super().__init__()
        self.log, self.inside, self.made = log, False, set()

    def __enter__(self):
        self.inside = True
        self.log.append(("enter",))
        self._mode = _MadeInside(self.made)
        self._mode.__enter__()
        return self

    def __exit__(self, *exc):
        self._mode.__exit__(*exc)
        self.inside = False
        self.log.append(("exit",))

    def record(self, *tensors):
        point = len([e for e in self.log if e[0] == "record"])
        self.log.append(("record", point, {id(t) for t in tensors}))
        return point

    def wait(self, point):
        self.log.append(("wait", point))

    def join(self):
        self.log.append(("join",))


def test_step_waits_for_each_selection_before_its_layers(monkeypatch):
    """The order the side stream relies on, checked on the CPU: every selection runs inside the
    side block, every tensor a layer reads from it was recorded (kept for the main stream), each
    group is awaited before the first layer that reads it, and the step joins at the end."""
    model = small_model(fresh_seed())
    inputs = make_inputs(fresh_seed())
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))  # the map's own selection: in line
    log = []
    side = _RecordingSideStream(log)
    monkeypatch.setattr(hptr.model._SideStream, "fork", classmethod(lambda cls, like: side))
    select = model._select

    def logged_select(*args, **kwargs):
        assert side.inside, "a selection ran outside the side stream's block"
        out = select(*args, **kwargs)
        log.append(("select", {id(t) for t in out}))
        return out

    monkeypatch.setattr(model, "_select", logged_select)
    for block in ("enhance_tl", "enhance_agent", "anchor_decoder"):
        for layer in getattr(model, block):
            def hook(module, args, block=block):
                # (x, pose, context, context pose, knn, ...): the side-stream tensors are the poses and knn
                used = {id(t) for t in (args[3], *args[4]) if isinstance(t, torch.Tensor)}
                log.append(("layer", block, used))
            layer.register_forward_pre_hook(hook)
    with torch.no_grad():
        session.step(*(inputs[k] for k in STEP_KEYS))

    kinds = [e[0] for e in log]
    assert kinds[0] == "enter" and kinds[-1] == "join" and kinds.count("select") == 5
    recorded = set().union(*(e[2] for e in log if e[0] == "record"))
    selected = set().union(*(e[1] for e in log if e[0] == "select"))
    assert selected <= recorded
    waited = set()
    first_wait = {"enhance_tl": 0, "enhance_agent": 1, "anchor_decoder": 2}
    for e in log:
        if e[0] == "wait":
            waited.add(e[1])
        if e[0] == "layer":
            assert first_wait[e[1]] in waited, f"{e[1]} ran before its selections were awaited"
            side_made = e[2] & (recorded | selected | side.made)
            assert side_made <= recorded, f"{e[1]} reads a tensor the side block made but never recorded"
            points = [r[1] for r in log if r[0] == "record" and r[2] & side_made]
            assert all(p in waited for p in points), f"{e[1]} reads a side-stream tensor not yet awaited"
