"""What hptr's layers keep for the backward, and that keeping less changes nothing.

The PointNet encoders (no concatenations: the pool of a stage enters the next linear once per
polyline, the final max is the last pool twice) and the feed-forward's ``ReluDropout`` (only its
output saved) must give the published form's outputs and gradients, ties at 0, padding nodes and
polylines with no valid node included, while autograd keeps fewer bytes."""

from __future__ import annotations

import math
from typing import Dict

import pytest
import torch
import torch.nn.functional as F

from helpers import fresh_seed, generator
from hptr.layers import FeedForward, PointNet, ReluDropout


def _published_pointnet(net: PointNet, x, valid):
    """The published form: every stage on the concatenation, -inf masked final max, zeroed
    invalid polylines (as tests/test_hptr_model.py's restatement)."""
    lin = net.node_mlp.linears
    h = F.relu(lin[1](F.relu(lin[0](x)))).masked_fill(~valid[..., None], 0.0)
    for layer in net.pool_linears:
        f = F.relu(layer(h).masked_fill(~valid[..., None], -math.inf))
        h = torch.cat([f, f.amax(dim=2, keepdim=True).expand_as(f)], dim=-1)
    emb = h.masked_fill(~valid[..., None], -math.inf).amax(dim=2)
    any_valid = valid.any(-1)
    return emb.masked_fill(~any_valid[..., None], 0.0), any_valid


def _pointnet_case(seed, dtype=torch.float64, n_layer=3):
    g = generator(seed)
    B, P, L, C, hidden = 2, 7, 5, 6, 16
    net = PointNet(C, hidden, n_layer=n_layer).to(dtype)
    with torch.no_grad():
        for p in net.parameters():  # negative biases: many ReLU zeros, so max ties at 0 occur
            p.copy_(torch.randn(p.shape, generator=g, dtype=dtype) * 0.6 - (0.3 if p.dim() == 1 else 0.0))
    x = torch.randn(B, P, L, C, generator=g, dtype=dtype)
    valid = torch.rand(B, P, L, generator=g) > 0.35
    valid[0, 0] = False  # a polyline with no valid node
    valid[1, 1] = True
    return net, x, valid


@pytest.mark.parametrize("n_layer", [2, 3, 4])
def test_pointnet_equals_the_published_form_with_gradients(n_layer):
    seed = fresh_seed()
    net, x, valid = _pointnet_case(seed, n_layer=n_layer)
    w = torch.randn(2, 7, 16, generator=generator(seed + 1), dtype=torch.float64)
    grads = []
    outs = []
    for fn in (lambda xi: net(xi, valid), lambda xi: _published_pointnet(net, xi, valid)):
        net.zero_grad(set_to_none=True)
        xi = x.clone().requires_grad_()
        emb, token_valid = fn(xi)
        (emb * w).sum().backward()
        outs.append((emb.detach(), token_valid))
        grads.append([xi.grad] + [p.grad for p in net.parameters()])
    (ours, ours_valid), (want, want_valid) = outs
    assert torch.equal(ours_valid, want_valid)
    assert torch.allclose(ours, want, rtol=1e-12, atol=1e-12), f"seed {seed}"
    assert torch.equal(ours[0, 0], torch.zeros(16, dtype=torch.float64))  # no valid node: all zero
    assert (ours == 0).any(), f"seed {seed}: the case has no max tie at 0"
    for got, expect in zip(*grads):
        assert torch.allclose(got, expect, rtol=1e-12, atol=1e-12), f"seed {seed}"


def test_pointnet_inference_and_hooked_pool_linear_give_the_same_values():
    """No autograd (the GEMM + ReLU epilogue path), fp32, and a pool linear with a hook (called
    on the concatenation, so its hook sees the published input): the published values."""
    seed = fresh_seed()
    net, x, valid = _pointnet_case(seed, dtype=torch.float32)
    with torch.no_grad():
        want, _ = _published_pointnet(net, x, valid)
        assert torch.allclose(net(x, valid)[0], want, rtol=1e-5, atol=1e-6), f"seed {seed}"
        seen = []
        net.pool_linears[1].register_forward_pre_hook(lambda m, args: seen.append(args[0].shape))
        assert torch.allclose(net(x, valid)[0], want, rtol=1e-5, atol=1e-6), f"seed {seed}"
    assert seen == [torch.Size([2, 7, 5, 16])]  # [f, pool(f)]: hidden channels


def _saved_bytes(fn) -> Dict[str, int]:
    """Bytes of the distinct storages autograd keeps while ``fn`` runs (parameters excluded)."""
    seen: Dict[int, int] = {}

    def pack(t):
        if not (t.requires_grad and t.is_leaf):
            s = t.untyped_storage()
            seen[s.data_ptr()] = s.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return seen


def test_pointnet_keeps_only_half_width_stage_features():
    """With autograd the stages keep [B, P, L, hidden / 2] features, not the [B, P, L, hidden]
    concatenations: beyond the node MLP's input and its two hidden-wide outputs, at most one
    half-width tensor per stage (plus per-polyline pools and masks)."""
    net, x, valid = _pointnet_case(fresh_seed(), dtype=torch.float32, n_layer=3)
    B, P, L, C = x.shape
    hidden = 16
    x = x.requires_grad_()
    ours = sum(_saved_bytes(lambda: net(x, valid)).values())
    published = sum(_saved_bytes(lambda: _published_pointnet(net, x, valid)).values())
    nodes = B * P * L * 4
    masks_and_pools = B * P * L * 2 + 2 * B * P * hidden * 4 * 2  # bool masks, pooled values
    assert ours <= nodes * (C + 2 * hidden + 2 * hidden // 2) + masks_and_pools, ours
    assert ours < published - nodes * hidden, (ours, published)  # at least a concatenation less


def test_relu_dropout_equals_the_composition_and_keeps_only_its_output():
    seed = fresh_seed()
    g = generator(seed)
    x = torch.randn(6, 40, generator=g)
    w = torch.randn(6, 40, generator=g)
    results = []
    for fused in (True, False):
        torch.manual_seed(seed % (1 << 31))
        xi = x.clone().requires_grad_()
        saved = _saved_bytes(lambda: results.append(
            (ReluDropout.apply(xi, 0.3) if fused else F.dropout(F.relu(xi), 0.3, training=True), xi)))
        y, xi = results[-1]
        (y * w).sum().backward()
        results[-1] = (y.detach(), xi.grad, sum(saved.values()))
    (y_f, g_f, saved_f), (y_c, g_c, saved_c) = results
    assert torch.equal(y_f, y_c), f"seed {seed}"  # the same draw
    assert torch.equal(g_f, g_c), f"seed {seed}"
    assert (y_f == 0).any() and (y_f > 0).any()
    assert saved_f == y_f.numel() * 4 < saved_c, (saved_f, saved_c)


def test_feed_forward_training_uses_relu_dropout_with_the_same_values():
    """FeedForward in training: ReluDropout in place of relu then dropout, the same values and
    gradients for the same seed (the composition, written out, as reference), and autograd keeps
    the ReLU's output and the dropout mask less."""
    seed = fresh_seed()
    g = generator(seed)
    ff = FeedForward(16, 48, dropout=0.2).train()
    x = torch.randn(3, 5, 16, generator=g)

    def composed(xi):
        n = ff.norm(xi)
        a = F.dropout(F.relu(ff.linear1(n)), 0.2, training=True)
        return xi + ff.dropout_out(ff.linear2(a))

    outs = []
    for fn in (ff, composed):
        torch.manual_seed(seed % (1 << 31))
        ff.zero_grad(set_to_none=True)
        xi = x.clone().requires_grad_()
        y = fn(xi)
        y.pow(2).sum().backward()
        outs.append((y.detach(), xi.grad, [p.grad for p in ff.parameters()]))
    (y0, gx0, gp0), (y1, gx1, gp1) = outs
    assert torch.equal(y0, y1) and torch.equal(gx0, gx1), f"seed {seed}"
    assert all(torch.equal(a, b) for a, b in zip(gp0, gp1)), f"seed {seed}"
    ours = sum(_saved_bytes(lambda: ff(x.clone().requires_grad_())).values())
    published = sum(_saved_bytes(lambda: composed(x.clone().requires_grad_())).values())
    hidden = 3 * 5 * 48
    # the ReLU's fp32 output and the dropout's mask (a bool on CUDA, the float noise on the CPU)
    assert published - ours >= hidden * (4 + 1), (ours, published)


def test_memory_census_script_counts_by_submodule(capsys):
    """benchmarks/memory_census.py (the CPU view of what a training forward keeps) on a small scene."""
    from benchmarks.memory_census import main

    main(["--agents", "8", "--map", "64"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("HPTR training forward, 8 agents, 64 polylines, bf16, backend reference")
    rows = {ln[:30].strip(): float(ln.split()[-2]) for ln in lines[1:]}
    assert {"knarpe attention", "map_encoder", "intra_map.0", "anchor_decoder.1"} <= set(rows), rows
    assert all(v >= 0 for v in rows.values())
