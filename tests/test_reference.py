"""The reference backend against the independent float64 loop oracle of tests/helpers.py:
attention (float64 tight, float32, bfloat16), neighbour selection, relative pose and the
pose encoding (formulas, channel order, published float32 frequencies)."""

from __future__ import annotations

import math

import pytest
import torch

import knarpe_kernels as kk
from knarpe_kernels import encoding, reference
from helpers import (fresh_seed, functional_weights, generator, knn_to_sets, load_params, make_params, make_scene,
                     oracle_attention, oracle_encoding, oracle_knn, oracle_rel_pose, rel_err, selection_to_sets,
                     xy_freqs_published, yaw_freqs)

# --------------------------------------------------------------------------------------------
# attention vs the oracle
# --------------------------------------------------------------------------------------------
# id: (B, M, N, D, H, d_rpe, G, k, kv_invalid_frac, q_invalid_frac, dist_limit, bias)
# dist_limit: None, a float, or "tensor" (a random [B, M] tensor)
BASE = dict(B=2, M=4, N=6, D=16, H=2, d_rpe=None, G=None, k=4, kv_inv=0.0, q_inv=0.0, lim=None, bias=True)
CASES_FP64 = {
    "G1": {},
    "G3": dict(G=3),
    "kv_invalid": dict(kv_inv=0.4),
    "q_invalid": dict(q_inv=0.4),
    "dist_limit_float": dict(lim=9.0),
    "dist_limit_tensor": dict(lim="tensor"),
    "k_gt_N": dict(N=4, k=7),
    "no_bias": dict(bias=False),
    "d_rpe16_D32": dict(D=32, H=4, d_rpe=16),
    "d_rpe8": dict(d_rpe=8),
    "one_head": dict(H=1),
    "k1": dict(k=1),
    "everything_G3": dict(G=3, N=5, k=6, kv_inv=0.3, q_inv=0.3, lim="tensor", bias=False, D=32, H=4, d_rpe=16),
}


def case(overrides):
    c = dict(BASE)
    c.update(overrides)
    return c


def build(c, seed, dtype=torch.float64, pose_dtype=None):
    sc = make_scene(seed, B=c["B"], M=c["M"], N=c["N"], D=c["D"], G=c["G"], dtype=dtype, pose_dtype=pose_dtype,
                    kv_invalid_frac=c["kv_inv"], q_invalid_frac=c["q_inv"])
    params = make_params(seed, c["D"], c["d_rpe"], bias=c["bias"], dtype=dtype)
    lim = c["lim"]
    if lim == "tensor":
        gen = generator(seed + 1)
        lim = (2.0 + 13.0 * torch.rand(c["B"], c["M"], generator=gen, dtype=torch.float64)).to(sc["q_pose"].dtype)
    return sc, params, lim


def run_module(c, sc, params, lim, dtype):
    module = kk.KnarpeAttention(c["D"], c["H"], d_rpe=c["d_rpe"], bias=c["bias"], backend="reference").to(dtype)
    load_params(module, params)
    with torch.no_grad():
        return module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], c["k"], kv_invalid=sc["kv_invalid"],
                      q_invalid=sc["q_invalid"], dist_limit=lim)


def run_oracle(c, sc, params, lim):
    return oracle_attention(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], c["k"], params, c["H"],
                            kv_invalid=sc["kv_invalid"], q_invalid=sc["q_invalid"], dist_limit=lim)


def empty_rows(out):
    """[B, M] True where the output of a query is all zeros."""
    flat = out.reshape(out.shape[0], out.shape[1], -1)
    return (flat == 0).all(-1)


@pytest.mark.parametrize("rep", [0, 1], ids=["r0", "r1"])
@pytest.mark.parametrize("name", list(CASES_FP64))
def test_reference_fp64_matches_oracle(name, rep):
    c = case(CASES_FP64[name])
    seed = fresh_seed()
    msg = f"case {name}, seed {seed}"
    sc, params, lim = build(c, seed)
    expected = run_oracle(c, sc, params, lim)

    out_module = run_module(c, sc, params, lim, torch.float64)
    assert out_module.dtype == torch.float64 and out_module.shape == sc["q"].shape, msg
    assert rel_err(out_module, expected) <= 1e-10, f"module: rel err {rel_err(out_module, expected):.3e}; {msg}"

    # the reference entry point itself, on the reference selection
    idx, masked = reference.knn_select(sc["q_pose"], sc["kv_pose"], c["k"], kv_invalid=sc["kv_invalid"],
                                       dist_limit=lim)
    w = functional_weights(params)
    out_ref = reference.knarpe_attention(
        sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], idx, masked, w["in_proj_weight"], w["in_proj_bias"],
        w["out_proj_weight"], w["out_proj_bias"], w["rpe_weight"], w["rpe_bias"], n_head=c["H"],
        q_invalid=sc["q_invalid"])
    assert rel_err(out_ref, expected) <= 1e-10, f"reference.knarpe_attention: {rel_err(out_ref, expected):.3e}; {msg}"

    # the functional API
    out_fn = kk.knarpe_attention(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], c["k"], **w, n_head=c["H"],
                                 kv_invalid=sc["kv_invalid"], q_invalid=sc["q_invalid"], dist_limit=lim,
                                 backend="reference")
    assert torch.equal(out_fn, out_module), msg

    # queries the oracle leaves empty are exactly zero
    oracle_empty = empty_rows(expected)
    assert torch.equal(out_module[oracle_empty], torch.zeros_like(out_module[oracle_empty])), msg


CASES_LOW = {
    "G1": dict(),
    "G3_masks": dict(G=3, kv_inv=0.3, q_inv=0.25),
    "dist_limit_tensor": dict(lim="tensor"),
    "k_gt_valid": dict(k=7, kv_inv=0.5),
    "no_bias": dict(bias=False),
    "d_rpe16": dict(d_rpe=16),
}
LOW_BASE = dict(B=2, M=6, N=10, D=32, H=4, k=5)


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.bfloat16, 1e-2)], ids=["fp32", "bf16"])
@pytest.mark.parametrize("name", list(CASES_LOW))
def test_reference_low_precision_vs_oracle(name, dtype, tol):
    """fp32 / bf16 features and weights, fp32 poses; the oracle gets the very same values in fp64."""
    c = case({**LOW_BASE, **CASES_LOW[name]})
    seed = fresh_seed()
    msg = f"case {name}, {dtype}, seed {seed}"
    sc, params, lim = build(c, seed, dtype=dtype, pose_dtype=torch.float32)
    expected = run_oracle(c, sc, params, lim)
    out = run_module(c, sc, params, lim, dtype)
    assert out.dtype == dtype and out.shape == sc["q"].shape, msg
    err = rel_err(out, expected)
    assert err <= tol, f"rel err {err:.3e} > {tol}; {msg}"
    oracle_empty = empty_rows(expected)
    assert torch.equal(out[oracle_empty], torch.zeros_like(out[oracle_empty])), msg


# --------------------------------------------------------------------------------------------
# neighbour selection vs the oracle
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("pose_dtype", [torch.float64, torch.float32], ids=["fp64", "fp32"])
@pytest.mark.parametrize("name", ["G1", "kv_invalid", "dist_limit_float", "dist_limit_tensor", "k_gt_N", "k1",
                                  "everything_G3"])
def test_knn_select_matches_oracle(name, pose_dtype):
    c = case(CASES_FP64[name])
    seed = fresh_seed()
    msg = f"case {name}, seed {seed}"
    sc, _, lim = build(c, seed, pose_dtype=pose_dtype)
    B, M, N, k = c["B"], c["M"], c["N"], c["k"]
    for fn in (kk.knn_select, reference.knn_select):
        idx, masked = fn(sc["q_pose"], sc["kv_pose"], k, kv_invalid=sc["kv_invalid"], dist_limit=lim)
        assert idx.dtype == torch.int64 and masked.dtype == torch.bool, msg
        assert idx.shape == (B, M, k) and masked.shape == (B, M, k), msg
        assert ((idx >= 0) & (idx < max(N, 1))).all(), msg
        sel = oracle_knn(sc["q_pose"].double(), sc["kv_pose"].double(), k, sc["kv_invalid"],
                         lim.double() if isinstance(lim, torch.Tensor) else lim)
        assert knn_to_sets(idx, masked) == selection_to_sets(sel), msg
        for b in range(B):
            for m in range(M):
                row = sel[b][m]
                for s in range(k):
                    if s < len(row):  # a real slot, ascending distance
                        j, is_masked = row[s]
                        assert bool(masked[b, m, s]) == is_masked, f"slot {b},{m},{s}; {msg}"
                        if not is_masked:
                            assert int(idx[b, m, s]) == j, f"slot {b},{m},{s}; {msg}"
                    else:  # fewer valid keys than k: empty slots
                        assert bool(masked[b, m, s]), f"slot {b},{m},{s} should be empty; {msg}"


# --------------------------------------------------------------------------------------------
# relative pose
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("idx_dtype", [torch.int64, torch.int32], ids=["int64", "int32"])
def test_relative_pose_matches_oracle(idx_dtype):
    seed = fresh_seed()
    gen = generator(seed)
    B, M, N, k = 2, 5, 7, 4
    sc = make_scene(seed, B=B, M=M, N=N)
    idx = torch.randint(0, N, (B, M, k), generator=gen).to(idx_dtype)
    rel = kk.relative_pose(sc["q_pose"], sc["kv_pose"], idx)
    assert rel.shape == (B, M, k, 3) and rel.dtype == torch.float64
    expected = torch.tensor([[[oracle_rel_pose(sc["q_pose"][b, m].tolist(), sc["kv_pose"][b, int(idx[b, m, s])].tolist())
                               for s in range(k)] for m in range(M)] for b in range(B)], dtype=torch.float64)
    assert (rel - expected).abs().max().item() <= 1e-12, f"seed {seed}"


def test_relative_pose_frame_convention():
    """A key straight ahead of a query facing +y lies on the query's +x axis; one to its left on +y."""
    q = torch.tensor([[[1.0, 2.0, math.pi / 2]]], dtype=torch.float64)
    kv = torch.tensor([[[1.0, 5.0, math.pi], [-3.0, 2.0, 0.0]]], dtype=torch.float64)
    rel = kk.relative_pose(q, kv, torch.tensor([[[0, 1]]]))
    expected = torch.tensor([[[[3.0, 0.0, math.pi / 2], [0.0, 4.0, -math.pi / 2]]]], dtype=torch.float64)
    assert (rel - expected).abs().max().item() <= 1e-12, rel


def test_relative_pose_dtypes_and_empty():
    seed = fresh_seed()
    sc = make_scene(seed, B=1, M=2, N=3, pose_dtype=torch.float32)
    idx = torch.zeros(1, 2, 2, dtype=torch.int64)
    assert kk.relative_pose(sc["q_pose"], sc["kv_pose"], idx).dtype == torch.float32
    assert kk.relative_pose(sc["q_pose"].bfloat16(), sc["kv_pose"].bfloat16(), idx).dtype == torch.float32
    rel = kk.relative_pose(sc["q_pose"], sc["kv_pose"][:, :0], idx)
    assert rel.shape == (1, 2, 2, 3)
    assert kk.relative_pose(sc["q_pose"][:, :0], sc["kv_pose"], idx[:, :0]).shape == (1, 0, 2, 3)


# --------------------------------------------------------------------------------------------
# pose encoding
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("d_rpe", [8, 16, 64, 256])
def test_pose_encoding_fp64_matches_oracle(d_rpe):
    seed = fresh_seed()
    gen = generator(seed)
    rel = torch.randn(3, 5, 3, generator=gen, dtype=torch.float64) * torch.tensor([30.0, 30.0, 4.0], dtype=torch.float64)
    rel[0, 0] = torch.tensor([4321.5, -2718.25, 100.0])  # far: a float32-vs-float64 frequency would show here
    rel[0, 1] = 0.0
    enc = kk.pose_encoding(rel, d_rpe)
    assert enc.shape == (3, 5, d_rpe) and enc.dtype == torch.float64
    expected = torch.tensor([[oracle_encoding(r, d_rpe) for r in row] for row in rel.tolist()], dtype=torch.float64)
    err = (enc - expected).abs().max().item()
    assert err <= 1e-11, f"max abs err {err:.3e}, seed {seed}"


@pytest.mark.parametrize("in_dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])
def test_pose_encoding_low_precision_input(in_dtype):
    """Computed (and returned) in float32 for any non-float64 input; the oracle gets the same rounded inputs."""
    seed = fresh_seed()
    gen = generator(seed)
    rel = (torch.randn(4, 6, 3, generator=gen, dtype=torch.float64) * 8).to(in_dtype)
    enc = kk.pose_encoding(rel, 32)
    assert enc.dtype == torch.float32 and enc.shape == (4, 6, 32)
    expected = torch.tensor([[oracle_encoding(r, 32) for r in row] for row in rel.double().tolist()],
                            dtype=torch.float64)
    err = (enc.double() - expected).abs().max().item()
    assert err <= 2e-5, f"max abs err {err:.3e}, seed {seed}"


def test_pose_encoding_channel_order():
    """[PE(x), PE(y), AE(yaw)], each with the cos half first."""
    x, y, a = 0.7, -1.3, 0.4
    enc = kk.pose_encoding(torch.tensor([x, y, a], dtype=torch.float64), 8)
    expected = [math.cos(x), math.sin(x), math.cos(y), math.sin(y),
                math.cos(a), math.cos(2 * a), math.sin(a), math.sin(2 * a)]
    assert enc.tolist() == pytest.approx(expected, abs=1e-15)

    f1 = float(torch.tensor(1000.0 ** -0.5, dtype=torch.float32))  # n = 4: t = 0, 1 -> 1, 1/1000^(2/4)
    enc = kk.pose_encoding(torch.tensor([x, y, a], dtype=torch.float64), 16)
    expected = ([math.cos(x), math.cos(f1 * x), math.sin(x), math.sin(f1 * x)]
                + [math.cos(y), math.cos(f1 * y), math.sin(y), math.sin(f1 * y)]
                + [math.cos(t * a) for t in (1, 2, 3, 4)] + [math.sin(t * a) for t in (1, 2, 3, 4)])
    assert enc.tolist() == pytest.approx(expected, rel=1e-6, abs=1e-7)


def test_pose_encoding_shapes():
    for shape in [(3,), (2, 3), (2, 4, 5, 3), (0, 3), (2, 0, 3)]:
        out = kk.pose_encoding(torch.zeros(shape, dtype=torch.float32), 24)
        assert out.shape == shape[:-1] + (24,)
    zero = kk.pose_encoding(torch.zeros(3), 16)
    assert zero.tolist() == [1, 1, 0, 0] * 2 + [1] * 4 + [0] * 4


@pytest.mark.parametrize("d_rpe", [8, 16, 64, 128, 256])
def test_frequencies_are_the_published_float32_values(d_rpe):
    n = d_rpe // 4
    # the published PositionalEmbedding(n, theta=1000) buffer, cos/sin interleaved duplicates
    published = (1.0 / (1000.0 ** (torch.arange(0, n, 2)[: n // 2].float() / n))).repeat_interleave(2, 0)
    assert published.dtype == torch.float32 and published.numel() == n
    f_xy = encoding.xy_frequencies(d_rpe)
    assert f_xy.dtype == torch.float32
    assert torch.equal(f_xy, published[::2])
    assert torch.equal(f_xy, torch.tensor(xy_freqs_published(d_rpe), dtype=torch.float32))
    # float64 requests carry the float32 values, not re-computed float64 ones
    assert torch.equal(encoding.xy_frequencies(d_rpe, torch.float64), published[::2].double())
    # and those are 1000^(-2t/n) to float32 precision
    exact = torch.tensor([1000.0 ** (-2 * t / n) for t in range(n // 2)], dtype=torch.float64)
    assert ((f_xy.double() - exact).abs() <= 2.5e-7 * exact).all()
    # the published PositionalEmbeddingRad(d_rpe / 2) buffer: 1, 1, 2, 2, ..., d_rpe/4, d_rpe/4
    published_yaw = (torch.arange(0, d_rpe // 4) + 1.0).repeat_interleave(2, 0)
    assert torch.equal(encoding.yaw_frequencies(d_rpe), published_yaw[::2])
    assert encoding.yaw_frequencies(d_rpe).tolist() == yaw_freqs(d_rpe)


def test_frequency_buffers_match_published_state_dict_sizes():
    """scr_womd: hidden 256 -> pose_rpe.pe_xy.freqs [64], pose_rpe.pe_yaw.freqs [128] (interleaved pairs)."""
    assert 2 * encoding.xy_frequencies(256).numel() == 64
    assert 2 * encoding.yaw_frequencies(256).numel() == 128
