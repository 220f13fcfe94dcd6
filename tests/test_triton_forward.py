"""The fused Triton forward against the float64 reference, through the Triton interpreter.

Every case draws fresh inputs; outputs of the kernel start as NaN (POISON_OUTPUTS) so an element
it fails to write shows. The reference runs in float64 on the same (dtype-rounded) inputs and
weights, so the bound measures the kernel's own arithmetic.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest
import torch

pytest.importorskip("triton")
if os.environ["TRITON_INTERPRET"] != "1":
    # session 50 ran this file on an H100 with TRITON_INTERPRET=0: its 27 G = 6 cases failed on
    # CPU tensors ("cannot be accessed from Triton"), which says nothing about the kernels
    pytest.skip("interpreter-only file (CPU tensors): run it with TRITON_INTERPRET=1; on a GPU the "
                "forward is checked by benchmarks/gpu_check.py and the GPU_TEST_FILES it lists",
                allow_module_level=True)

import knarpe_kernels as kk  # noqa: E402
from knarpe_kernels.triton import attention_fwd  # noqa: E402

from helpers import (assert_layer_output, fresh_seed, load_params, make_params, make_scene, reference_and_fast,  # noqa: E402
                     rel_err)

TOL = {torch.float64: 1e-12, torch.float32: 1e-5, torch.float16: 1e-2, torch.bfloat16: 1e-2}
DTYPE_ID = {torch.float64: "fp64", torch.float32: "fp32", torch.float16: "fp16", torch.bfloat16: "bf16"}


@pytest.fixture(autouse=True)
def poison_outputs(monkeypatch):
    monkeypatch.setattr(attention_fwd, "POISON_OUTPUTS", True)


def _modules(D, H, d_rpe, bias, dtype, seed):
    return reference_and_fast(seed, D, H, d_rpe, bias, dtype)


def _compare(case_id, *, B=2, M=5, N=23, D=32, H=2, G=None, k=7, d_rpe=None, dtype=torch.float32, bias=True,
             kv_invalid_frac=0.0, q_invalid_frac=0.0, dist_limit=None, fused=True, seed=None, pose_dtype=None):
    seed = fresh_seed() if seed is None else seed
    msg = f"[{case_id} seed={seed}]"
    if pose_dtype is None:
        pose_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    scene = make_scene(seed, B=B, M=M, N=N, D=D, G=G, dtype=torch.float64, pose_dtype=pose_dtype,
                       kv_invalid_frac=kv_invalid_frac, q_invalid_frac=q_invalid_frac)
    ref, fast = _modules(D, H, d_rpe, bias, dtype, seed)
    q, kv = scene["q"].to(dtype), scene["kv"].to(dtype)
    if dist_limit == "tensor":
        dist_limit = torch.rand(B, M, generator=torch.Generator().manual_seed(seed)) * 12.0
    masks = dict(kv_invalid=scene["kv_invalid"], q_invalid=scene["q_invalid"], dist_limit=dist_limit)
    knn_ref = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                            dist_limit=dist_limit, backend="reference")
    with torch.no_grad():
        expect = ref(q.double(), kv.double(), scene["q_pose"], scene["kv_pose"], knn=knn_ref,
                     q_invalid=scene["q_invalid"])
        if fused:
            out, (idx, masked) = fast(q, kv, scene["q_pose"], scene["kv_pose"], k, return_knn=True, **masks)
            # the kernel's own selection equals the reference's as sets (inputs are tie-free)
            n_ok = ~knn_ref[1]
            assert torch.equal(masked, knn_ref[1] | (scene["q_invalid"][..., None] if scene["q_invalid"] is not None
                                                   else torch.zeros_like(masked))), msg
            assert torch.equal(idx[n_ok], knn_ref[0][n_ok]), msg
            assert int(idx.min()) >= 0 and int(idx.max()) < max(N, 1), msg
        else:
            out = fast(q, kv, scene["q_pose"], scene["kv_pose"], knn=knn_ref, q_invalid=scene["q_invalid"])
    assert_layer_output(out, expect, dtype, q.shape, TOL[dtype], knn_ref[1], scene["q_invalid"], msg)


SWEEP = [
    # id, kwargs
    ("base", dict()),
    ("k1", dict(k=1)),
    ("k37_odd", dict(N=61, k=37)),
    ("k_gt_N", dict(N=5, k=9)),
    ("B1_M1", dict(B=1, M=1)),
    ("B3_M17", dict(B=3, M=17, N=40)),
    ("G6", dict(G=6, k=11)),
    ("G3_H4", dict(G=3, D=64, H=4, k=9)),
    ("dh16", dict(D=64, H=4)),
    ("dh32", dict(D=64, H=2)),
    ("dh64", dict(D=128, H=2)),
    ("dh128", dict(D=128, H=1, k=5)),
    ("H3_nonpow2_D", dict(D=48, H=3)),
    ("drpe16", dict(d_rpe=16)),
    ("drpe24_nonpow2", dict(d_rpe=24)),
    ("drpe64", dict(d_rpe=64)),
    ("nobias", dict(bias=False)),
    ("kv_invalid", dict(kv_invalid_frac=0.4)),
    ("q_invalid", dict(q_invalid_frac=0.4)),
    ("limit_float", dict(dist_limit=6.0)),
    ("limit_tensor", dict(dist_limit="tensor")),
    ("limit_tiny_all_empty", dict(dist_limit=1e-3)),
    ("all_masks_G6", dict(G=6, kv_invalid_frac=0.3, q_invalid_frac=0.2, dist_limit="tensor", k=13)),
]


FP64_POSE_CASES = [
    ("bf16_heads", dict(dtype=torch.bfloat16)),
    ("fp16_heads", dict(dtype=torch.float16)),
    ("bf16_G3_tensor_core", dict(dtype=torch.bfloat16, G=3, D=64, H=4, k=9)),
    ("fp16_G6_masks", dict(dtype=torch.float16, G=6, k=11, kv_invalid_frac=0.3, q_invalid_frac=0.2)),
]


@pytest.mark.parametrize("fused", [True, False], ids=["selecting", "given_knn"])
@pytest.mark.parametrize("case_id,kwargs", FP64_POSE_CASES, ids=[c[0] for c in FP64_POSE_CASES])
def test_fp64_poses_with_16bit_features(case_id, kwargs, fused):
    """Poses in fp64 (the geometry stays fp64), features in 16 bits: the encodings are rounded to
    the dots' dtype through fp32 (a direct fp64 -> bf16 cast gave rel err ~0.5 under the
    interpreter, session 32)."""
    _compare(case_id, pose_dtype=torch.float64, fused=fused, **kwargs)


@pytest.mark.parametrize("selection", ["one_launch", "two_launches", "given_knn"])
@pytest.mark.parametrize("case_id,kwargs", SWEEP, ids=[c[0] for c in SWEEP])
def test_forward_fp32_sweep(case_id, kwargs, selection, monkeypatch):
    """one_launch: selection inside the attention kernel; two_launches: selection kernel, then
    attention; given_knn: a reused selection."""
    monkeypatch.setattr(attention_fwd, "FUSE_SELECTION", selection == "one_launch")
    _compare(case_id, fused=selection != "given_knn", **kwargs)


COMPACT_SWEEP = [c for c in SWEEP if c[0] in ("base", "k37_odd", "G6", "G3_H4", "dh16", "dh128", "H3_nonpow2_D",
                                                "drpe24_nonpow2", "nobias", "limit_tiny_all_empty", "all_masks_G6")]
COMPACT_SWEEP += [("G6_bf16", dict(G=6, k=11, dtype=torch.bfloat16)), ("G6_fp64", dict(G=6, k=11, dtype=torch.float64)),
                  ("G6_fp16_dh32", dict(G=6, D=64, H=2, k=9, dtype=torch.float16))]


@pytest.mark.parametrize("selection", ["one_launch", "given_knn"])
@pytest.mark.parametrize("case_id,kwargs", COMPACT_SWEEP, ids=[c[0] for c in COMPACT_SWEEP])
def test_forward_compact_heads_variant(case_id, kwargs, selection, monkeypatch):
    """The tensor-core kernel's COMPACT variant (per-head k/v dots, [rows, d_head] v accumulators)
    computes the same function; G = 1 cases go through it with the heads kernel off."""
    monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", True)
    monkeypatch.setattr(attention_fwd, "HEADS_KERNEL", False)
    monkeypatch.setattr(attention_fwd, "FUSE_SELECTION", selection == "one_launch")
    _compare(case_id, fused=selection != "given_knn", **kwargs)


BLOCK_16BIT_SWEEP = [("G6_bf16", dict(G=6, k=11, dtype=torch.bfloat16)),
                     ("G3_bf16_H4", dict(G=3, D=64, H=4, k=9, dtype=torch.bfloat16)),
                     ("G6_fp16_masks", dict(G=6, k=11, kv_invalid_frac=0.3, q_invalid_frac=0.2, dtype=torch.float16))]


@pytest.mark.parametrize("selection", ["one_launch", "given_knn"])
@pytest.mark.parametrize("case_id,kwargs", BLOCK_16BIT_SWEEP, ids=[c[0] for c in BLOCK_16BIT_SWEEP])
def test_forward_16bit_groups_block_diagonal_layout(case_id, kwargs, selection, monkeypatch):
    """v39 runs the 16-bit G > 1 forward compact first; the block-diagonal layout is its fallback
    (where compact does not fit) and must stay right."""
    monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", False)
    monkeypatch.setattr(attention_fwd, "COMPACT_16BIT_FORWARD", False)
    monkeypatch.setattr(attention_fwd, "FUSE_SELECTION", selection == "one_launch")
    _compare(case_id, fused=selection != "given_knn", **kwargs)


SPLIT_SWEEP = [
    ("k40", dict(N=61, k=40)),
    ("k33_G6", dict(G=6, N=50, k=33)),
    ("k_gt_N", dict(N=20, k=45)),
    ("masks", dict(G=6, N=70, k=37, kv_invalid_frac=0.3, q_invalid_frac=0.2, dist_limit="tensor")),
    ("limit_tiny_all_empty", dict(N=50, k=40, dist_limit=1e-3)),
    ("fp64", dict(N=61, k=40, dtype=torch.float64)),
    ("bf16", dict(N=61, k=40, dtype=torch.bfloat16)),
]


@pytest.mark.parametrize("splits", [2, 3])
@pytest.mark.parametrize("case_id,kwargs", SPLIT_SWEEP, ids=[c[0] for c in SPLIT_SWEEP])
def test_forward_split_neighbour_lists(case_id, kwargs, splits, monkeypatch):
    """Each query's list split over programs (flash-decoding), merged by log-sum-exp: the same
    function, including splits or whole queries with no neighbour."""
    monkeypatch.setattr(attention_fwd, "SPLITS", splits)
    monkeypatch.setattr(attention_fwd, "SPLIT_ALIGN", 16)  # the interpreter's BLOCK_K
    n, split_len = attention_fwd.split_count(2, 5, kwargs["k"], torch.device("cpu"))
    assert n == min(splits, -(-kwargs["k"] // 16)) and split_len % 16 == 0 and n * split_len >= kwargs["k"]
    _compare(case_id, fused=True, **kwargs)


WIDE_CHUNK_CASES = [
    # id, kwargs, forced splits: lists not a multiple of 64 slots; split lists 64 slots each
    ("G6_k70_whole", dict(G=6, N=90, k=70), 1),
    ("G6_k130_3x64", dict(G=6, N=150, k=130), 3),
    ("G6_masks_3x64", dict(G=6, N=150, k=129, kv_invalid_frac=0.3, q_invalid_frac=0.2, dist_limit="tensor"), 3),
    ("G6_bf16_3x64", dict(G=6, N=150, k=130, dtype=torch.bfloat16), 3),
]


@pytest.mark.parametrize("case_id,kwargs,splits", WIDE_CHUNK_CASES, ids=[c[0] for c in WIDE_CHUNK_CASES])
def test_group_forward_at_v37_wide_chunks(case_id, kwargs, splits, monkeypatch):
    """v37's 64-slot chunks of the G > 1 forward (its CUDA config for 16-bit inputs, run here
    through the interpreter at that BLOCK_K): lists shorter than or not a multiple of a chunk, and
    lists split into 64-slot parts, against the reference."""
    monkeypatch.setattr(attention_fwd, "INTERPRETER_CONFIG", dict(BLOCK_K=attention_fwd.WIDE_BLOCK_K, num_warps=4))
    monkeypatch.setattr(attention_fwd, "SPLITS", splits)
    monkeypatch.setattr(attention_fwd, "SPLIT_ALIGN", attention_fwd.WIDE_BLOCK_K)
    n, split_len = attention_fwd.split_count(2, 5, kwargs["k"], torch.device("cpu"))
    assert n == splits and (n == 1 or split_len == attention_fwd.WIDE_BLOCK_K)
    _compare(case_id, fused=False, **kwargs)


def test_v37_wide_chunks_only_where_chunks_fit_the_splits():
    """Which tensor-core forward launches take v37's configs: G > 1 with fp32 poses, whole lists or
    splits a multiple of 64 slots long; the autotuner keeps BLOCK_K = 64 to such launches on the
    tensor cores (a 64-slot chunk would walk the next split's slots of a 32-slot split)."""
    f32, f64 = torch.float32, torch.float64
    assert attention_fwd.wide_chunks(6, False, f32, 1, 360)
    assert attention_fwd.wide_chunks(6, False, f32, 6, 64) and attention_fwd.wide_chunks(6, False, f32, 2, 192)
    assert not attention_fwd.wide_chunks(6, False, f32, 4, 96)
    assert not attention_fwd.wide_chunks(1, False, f32, 1, 36)
    assert not attention_fwd.wide_chunks(6, True, f32, 1, 360)  # v33's shared keys: not timed
    assert not attention_fwd.wide_chunks(6, False, f64, 1, 360)  # fp64 poses spill at 64 slots
    assert attention_fwd.fixed_fwd_config(torch.bfloat16, True) == dict(BLOCK_K=64, num_warps=8, num_stages=1)
    assert attention_fwd.fixed_fwd_config(torch.float32, True) == dict(BLOCK_K=16, num_warps=8, num_stages=1)
    assert attention_fwd.fixed_fwd_config(torch.bfloat16) == dict(BLOCK_K=32, num_warps=8)

    import triton

    configs = attention_fwd._knarpe_fwd_tuned.configs
    assert any(c.kwargs["BLOCK_K"] == 64 for c in configs)

    def kept(dtype, wide, precision="tf32"):
        args = {"q_ptr": torch.empty(1, dtype=dtype), "q_pose_ptr": torch.empty(1)}
        return {(c.kwargs["BLOCK_K"], c.num_warps, c.num_stages)
                for c in attention_fwd.prune_wide_configs(configs, args, DOT_PRECISION=precision, WIDE_CHUNKS=wide)}
    assert (64, 8, 1) in kept(torch.bfloat16, True)
    assert all(bk < 64 for bk, _, _ in kept(torch.bfloat16, False))
    assert kept(torch.float32, True, "ieee") == {(16, 8, 3), (32, 8, 3), (16, 8, 1)}  # FMA units: 8 warps
    assert all(bk >= 32 for bk, _, _ in kept(torch.bfloat16, True))  # prune_tile_configs still applies
    assert isinstance(configs[0], triton.Config)


def test_v37_switch_and_its_ab_variant(monkeypatch):
    """GROUP_LAUNCH_CONFIGS = False gives every launch the configs before v37; bench_ab's opt-in
    "whole+pre-v37" variant sets exactly that inside its block and restores it after."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from benchmarks.bench_ab import VARIANT_KNOBS, kernel_knobs

    assert attention_fwd.wide_chunks(6, False, torch.float32, 1, 360)
    with kernel_knobs(VARIANT_KNOBS["whole+pre-v37"]):
        assert not attention_fwd.wide_chunks(6, False, torch.float32, 1, 360)
    assert attention_fwd.GROUP_LAUNCH_CONFIGS and attention_fwd.wide_chunks(6, False, torch.float32, 1, 360)


MERGE_SHAPES = [
    # (S, B, M, G, D, H, d_rpe): odd row counts (not a multiple of the kernel's 8 rows), d_head and
    # d_rpe not powers of two, S not a power of two
    ("S2 G1", (2, 1, 5, 1, 8, 2, 8)),
    ("S3 G6 odd", (3, 2, 3, 6, 12, 2, 24)),
    ("S5 hptr-anchor", (5, 1, 4, 6, 64, 4, 64)),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["fp32", "fp64"])
@pytest.mark.parametrize("shape_id,shape", MERGE_SHAPES, ids=[c[0] for c in MERGE_SHAPES])
def test_merge_splits_kernel_matches_torch_merge(shape_id, shape, dtype):
    """The one-launch merge of split softmax states equals the torch merge (log-sum-exp weights),
    on rows where some splits or every split saw no neighbour (lse = -inf, zero states)."""
    S, B, M, G, D, H, d_rpe = shape
    gen = torch.Generator().manual_seed(fresh_seed())
    lse = torch.randn(S, B, M, G, H, generator=gen, dtype=dtype) * 4
    empty = torch.rand(S, B, M, G, H, generator=gen) < 0.3
    empty[:, 0, 0] = True  # a query with no neighbour in any split
    lse = lse.masked_fill(empty, -float("inf"))
    z = torch.randn(S, B, M, G, H, D // H, generator=gen, dtype=dtype).masked_fill(empty[..., None], 0.0)
    sigma = torch.randn(S, B, M, G, H, d_rpe, generator=gen, dtype=dtype).masked_fill(empty[..., None], 0.0)
    kept = torch.rand(S, B, M, G, H, generator=gen, dtype=dtype).masked_fill(empty, 0.0)
    z = z.reshape(S, B, M, G, D)
    expect = attention_fwd.merge_splits(z, sigma, lse, kept)
    got = attention_fwd.merge_splits_triton(z, sigma, lse, kept)
    for name, e, g in zip(("z", "sigma", "lse", "kept"), expect, got):
        assert g.shape == e.shape and g.dtype == e.dtype, name
        assert not torch.isnan(g).any(), f"{shape_id} {name}: NaN (an unwritten element)"
        assert torch.equal(torch.isinf(g), torch.isinf(e)), name
        finite = torch.isfinite(e)
        assert rel_err(g[finite], e[finite]) < TOL[dtype], name
    assert torch.equal(got[0][0, 0], torch.zeros_like(got[0][0, 0]))  # no neighbour anywhere: exactly 0


EPILOGUE_SWEEP = [
    # 16-bit inference: the value epilogue kernel (z + W^v sigma, merge of split lists) in place of
    # the fp32 GEMM and cast; d_head and d_rpe not powers of two, queries with no neighbour
    ("G1_bf16", dict(dtype=torch.bfloat16, q_invalid_frac=0.3)),
    ("G3_fp16", dict(G=3, D=64, H=4, dtype=torch.float16)),
    ("H3_drpe24_bf16", dict(D=48, H=3, d_rpe=24, dtype=torch.bfloat16, kv_invalid_frac=0.3)),
    ("nobias_bf16", dict(bias=False, dtype=torch.bfloat16)),
]


@pytest.mark.parametrize("splits", [1, 3])
@pytest.mark.parametrize("case_id,kwargs", EPILOGUE_SWEEP, ids=[c[0] for c in EPILOGUE_SWEEP])
def test_value_epilogue_kernel_matches_reference(case_id, kwargs, splits, monkeypatch):
    """The fused value epilogue runs (counted) and the output matches the float64 reference,
    whole lists and lists split over programs."""
    monkeypatch.setattr(attention_fwd, "SPLITS", splits)
    monkeypatch.setattr(attention_fwd, "SPLIT_ALIGN", 16)  # the interpreter's BLOCK_K
    calls = []
    real = attention_fwd.value_epilogue
    monkeypatch.setattr(attention_fwd, "value_epilogue", lambda *a: calls.append(a[0].dim()) or real(*a))
    _compare(case_id, fused=False, **{**dict(N=61, k=40), **kwargs})
    assert calls == [5 if splits > 1 else 4], calls


KEPT_COLUMN_SHAPES = [
    # (id, S, H, DH, dtype): H = 4 (HPTR: 4 kept columns, 4 of zeros), 3 (5 of zeros), 8 (none)
    ("H4_bf16", 1, 4, 16, torch.bfloat16),
    ("H4_S3_bf16", 3, 4, 16, torch.bfloat16),
    ("H3_fp16", 2, 3, 16, torch.float16),
    ("H8_bf16", 1, 8, 16, torch.bfloat16),
]


@pytest.mark.parametrize("case_id,S,H,DH,dtype", KEPT_COLUMN_SHAPES, ids=[c[0] for c in KEPT_COLUMN_SHAPES])
def test_value_epilogue_writes_kept_columns(case_id, S, H, DH, dtype):
    """with_kept: the same z + W^v_h sigma in the first D columns, kept (rounded) in the next H,
    zeros up to a 16-byte row (outputs start as NaN: an unwritten pad would show)."""
    g = torch.Generator().manual_seed(fresh_seed())
    B, M, G, d_rpe = 2, 7, 3, 24  # 42 rows: not a multiple of the kernel's 16
    D = H * DH
    z, sigma = torch.randn(S, B, M, G, D, generator=g), torch.randn(S, B, M, G, H, d_rpe, generator=g)
    lse, kept = torch.randn(S, B, M, G, H, generator=g), torch.rand(S, B, M, G, H, generator=g)
    lse[:, 0, 0] = -math.inf  # a query with no neighbour in any split: kept 0
    kept[:, 0, 0] = 0.0
    wv = torch.randn(H, DH, d_rpe, generator=g).to(dtype)
    plain, lse0, kept0 = attention_fwd.value_epilogue(z, sigma, lse, kept, wv)
    ext, lse1, kept1 = attention_fwd.value_epilogue(z, sigma, lse, kept, wv, with_kept=True)
    C = attention_fwd.kept_columns(H, dtype)
    assert ext.shape == (B, M, G, D + C) and ext.dtype == dtype and (D + C) * dtype.itemsize % 16 == 0
    assert torch.equal(ext[..., :D], plain) and torch.equal(lse1, lse0) and torch.equal(kept1, kept0)
    # one rounding of kept (to nearest on the GPU and under the suite's interpreter fix; a unit of
    # the last place allows the plain interpreter's truncation, KNARPE_PLAIN_INTERPRETER=1)
    ulp = 2.0 ** (-7 if dtype == torch.bfloat16 else -10)
    assert torch.allclose(ext[..., D:D + H].float(), kept0, rtol=ulp, atol=0.0)
    assert torch.equal(ext[..., D + H:], torch.zeros_like(ext[..., D + H:]))
    assert torch.equal(ext[0, 0, :, D:D + H], torch.zeros(G, H, dtype=dtype))


QUERY_ROW_CASES = [  # (id, G, dtype): the heads kernel (G = 1), the dot kernel, its chunked fp32 dots
    ("heads-bf16", 1, torch.bfloat16), ("heads-fp32", 1, torch.float32),
    ("dots-G3-bf16", 3, torch.bfloat16), ("dots-G3-fp32", 3, torch.float32),
]


@pytest.mark.parametrize("case_id,G,dtype", QUERY_ROW_CASES, ids=[c[0] for c in QUERY_ROW_CASES])
def test_kernels_read_q_and_qhat_as_column_ranges(case_id, G, dtype):
    """q and q-hat as column ranges of one [B, M, G, D + gap + H d_rpe + gap] buffer, kv_proj as
    one of a [B, N, 2D + gap] buffer (what the 16-bit inference projections hand over), the gaps
    NaN: the same outputs, bitwise, as from contiguous copies; a layout the kernels cannot read
    in place (a transposed q) is copied."""
    g = torch.Generator().manual_seed(fresh_seed())
    B, M, N, H, DH, d_rpe, k = 2, 5, 19, 2, 16, 24, 7
    D = H * DH
    row = D + 8 + H * d_rpe + 8
    buf = torch.full((B, M, G, row), math.nan, dtype=dtype)
    q_scaled = buf[..., :D]
    qhat = buf[..., D + 8:D + 8 + H * d_rpe].unflatten(-1, (H, d_rpe))
    q_scaled.copy_(torch.randn(B, M, G, D, generator=g))
    qhat.copy_(torch.randn(B, M, G, H, d_rpe, generator=g) * 0.1)
    kv_buf = torch.full((B, N, 2 * D + 24), math.nan, dtype=dtype)
    kv_proj = kv_buf[..., 8:8 + 2 * D]
    kv_proj.copy_(torch.randn(B, N, 2 * D, generator=g))
    q_pose, kv_pose = torch.randn(B, M, 3, generator=g) * 4, torch.randn(B, N, 3, generator=g) * 4
    knn = kk.knn_select(q_pose, kv_pose, k, backend="reference")
    run = lambda qs, qh, kvp=kv_proj: attention_fwd.attention_core_forward(qs, qh, kvp, q_pose, kv_pose, k,
                                                                             knn=knn)[:4]
    assert attention_fwd.query_row_strides(q_scaled, qhat)[2:] == (row, row)
    assert attention_fwd.key_row_stride(kv_proj)[1] == 2 * D + 24
    want = run(q_scaled.contiguous(), qhat.contiguous(), kv_proj.contiguous())
    got = run(q_scaled, qhat)
    for name, a, b in zip(("z", "sigma", "lse", "kept"), got, want):
        assert not a.isnan().any() and torch.equal(a, b), f"{case_id}: {name}"
    q_t = q_scaled.contiguous().transpose(0, 1).contiguous().transpose(0, 1)  # [B, M] strides swapped
    _, _, q_row, _ = attention_fwd.query_row_strides(q_t, qhat)
    assert q_row == D
    assert all(torch.equal(a, b) for a, b in zip(run(q_t, qhat), want))
    kv_t = kv_proj.contiguous().transpose(0, 1).contiguous().transpose(0, 1)
    assert attention_fwd.key_row_stride(kv_t)[1] == 2 * D
    assert all(torch.equal(a, b) for a, b in zip(run(q_scaled, qhat, kv_t), want))


@pytest.mark.parametrize("bias", [True, False], ids=["bias", "nobias"])
def test_bf16_inference_call_projects_out_in_one_gemm(bias, monkeypatch):
    """16-bit inference: q and q-hat come from one GEMM, kept rides in the epilogue's extra
    columns, so after the kernel one GEMM gives the output (no cast of kept, no K = H GEMM); the
    output matches the reference."""
    from torch.utils._python_dispatch import TorchDispatchMode

    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=5, N=30, D=32, G=1, dtype=torch.float64)
    ref, fast = _modules(32, 2, None, bias, torch.float32, seed)
    gemms = []

    class CountGemms(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.__name__.split(".")[0] in ("mm", "addmm", "bmm", "baddbmm"):
                gemms.append(func.__name__.split(".")[0])
            return func(*args, **(kwargs or {}))

    q, kv = scene["q"].float(), scene["kv"].float()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast(q, kv, scene["q_pose"], scene["kv_pose"], 9)  # the derived weights, made once
        with CountGemms():
            got = fast(q, kv, scene["q_pose"], scene["kv_pose"], 9)
    want = ref(scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], 9)
    # [q | qhat] in one GEMM, kv in one, then the output in one
    assert len(gemms) == 3 and gemms[-1] == "mm", gemms
    tokens = q[:, :, 0]  # [B, M, D]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast(tokens, tokens, scene["q_pose"], scene["q_pose"], 4)
        gemms.clear()
        with CountGemms():
            got_self = fast(tokens, tokens, scene["q_pose"], scene["q_pose"], 4)
    tokens64 = scene["q"][:, :, 0]
    want_self = ref(tokens64, tokens64, scene["q_pose"], scene["q_pose"], 4)
    # self-attention (kv is q): [q | qhat | k v] in one GEMM, then the output
    assert len(gemms) == 2 and gemms[-1] == "mm", gemms
    assert rel_err(got_self, want_self) <= 1e-2, f"seed {seed}"
    # ONE_GEMM_PROJECTION off (A/B runs): a GEMM per projection, the same values
    monkeypatch.setattr(attention_fwd, "ONE_GEMM_PROJECTION", False)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast(tokens, tokens, scene["q_pose"], scene["q_pose"], 4)  # its derived weights, made once
        gemms.clear()
        with CountGemms():
            apart = fast(tokens, tokens, scene["q_pose"], scene["q_pose"], 4)
    assert len(gemms) == 4, gemms
    assert rel_err(apart, got_self) <= 1e-2 and rel_err(apart, want_self) <= 1e-2, f"seed {seed}"
    assert rel_err(got, want) <= 1e-2, f"seed {seed}"


def test_value_epilogue_equals_the_separate_launches(monkeypatch):
    """FUSED_VALUE_EPILOGUE off (merge, fp32 GEMM, cast) and on agree to bf16 rounding."""
    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=5, N=40, D=32, G=2, dtype=torch.float64)
    ref, fast = _modules(32, 2, None, True, torch.bfloat16, seed)
    knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], 20, backend="reference")
    outs = []
    for fused in (False, True):
        monkeypatch.setattr(attention_fwd, "FUSED_VALUE_EPILOGUE", fused)
        with torch.no_grad():
            outs.append(fast(scene["q"].bfloat16(), scene["kv"].bfloat16(), scene["q_pose"], scene["kv_pose"], knn=knn))
    assert rel_err(outs[1], outs[0]) < 1e-2, f"seed {seed}"


def test_split_count_heuristic_fills_the_gpu_without_depending_on_tuning_keys(monkeypatch):
    monkeypatch.setattr(attention_fwd, "_sm_count", lambda device: 132)
    dev = torch.device("cuda")
    monkeypatch.setattr(attention_fwd, "SPLITS", None)
    assert attention_fwd.split_count(1, 16384, 36, dev) == (1, 64)  # many queries: no split
    n, split_len = attention_fwd.split_count(1, 64, 360, dev)  # anchor-to-all: 64 programs alone
    assert n > 1 and split_len % attention_fwd.SPLIT_ALIGN == 0 and n * split_len >= 360
    assert (n - 1) * split_len < 360  # no empty split
    assert attention_fwd.split_count(1, 1, 5, dev) == (1, 32)  # one chunk cannot split


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16], ids=lambda d: DTYPE_ID[d])
@pytest.mark.parametrize("G", [None, 6], ids=["G1", "G6"])
def test_forward_dtypes(dtype, G):
    _compare(f"{DTYPE_ID[dtype]}", dtype=dtype, G=G, k=9, kv_invalid_frac=0.2)


def test_autocast_bf16_matches_linear_dtype_behaviour():
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=4, N=12, D=32, dtype=torch.float32, pose_dtype=torch.float32)
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    ref = kk.KnarpeAttention(32, 2, backend="reference")
    ref.load_state_dict(fast.state_dict())
    args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], 5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = fast(*args)
        expect = ref(*args)
        linear = torch.nn.functional.linear(scene["q"], fast.out_proj_weight)
    assert out.dtype == linear.dtype == torch.bfloat16
    assert rel_err(out, expect) <= 2e-2, f"seed={seed}"


@pytest.mark.parametrize("autocast", [False, True], ids=["plain", "autocast"])
def test_self_attention_with_one_mask_and_nan_padding(autocast):
    """Self-attention (q is kv) with one mask for queries and keys: the triton inference call
    zeroes one copy of the tokens (cast first and zeroed in place under autocast) and leaves the
    caller's tensor as it was; the result is the one from separately zeroed, pre-cast inputs, and
    padded queries give exactly 0."""
    seed = fresh_seed()
    D, H, k = 32, 2, 5
    scene = make_scene(seed, B=2, M=9, N=9, D=D, dtype=torch.float32, pose_dtype=torch.float32)
    invalid = torch.zeros(2, 9, dtype=torch.bool)
    invalid[0, 3] = invalid[1, 0] = invalid[1, 8] = True
    tokens = scene["q"].masked_fill(invalid[..., None], math.nan)
    kept = tokens.clone()
    pose = scene["q_pose"]
    params = make_params(seed, D, dtype=torch.float32)
    fast = load_params(kk.KnarpeAttention(D, H, backend="triton"), params)
    dtype = torch.bfloat16 if autocast else torch.float32
    clean = tokens.masked_fill(invalid[..., None], 0.0).to(dtype)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        got = fast(tokens, tokens, pose, pose, k, q_invalid=invalid, kv_invalid=invalid)
        want = fast(clean, clean.clone(), pose, pose, k, q_invalid=invalid, kv_invalid=invalid)
    assert got.dtype == dtype
    assert torch.equal(tokens.isnan(), kept.isnan()) and torch.equal(tokens.nan_to_num(), kept.nan_to_num()), \
        "the caller's tokens were modified"
    assert torch.isfinite(got).all(), f"seed={seed}"
    assert torch.equal(got[invalid], torch.zeros_like(got[invalid])), f"seed={seed}"
    assert torch.equal(got, want), f"max diff {(got - want).abs().max():.2e}, seed={seed}"


@pytest.mark.parametrize("grad", [False, True], ids=["inference", "training"])
@pytest.mark.parametrize("G", [None, 6], ids=["G1", "G6"])
def test_autocast_bf16_error_is_the_reference_backends(G, grad):
    """Under bf16 autocast the kernels are as accurate as the reference backend under the same
    autocast, both against float64: no extra rounding of their own (the 16-bit inference path
    rounds sigma for its value epilogue, a GEMM-sized rounding). Kernel / reference error ratio
    over 150 seeds of each parametrisation: at most 1.09 (errors <= 6e-3); with the interpreter's
    own truncating bf16 conversions it was ~2 (tests/triton_interpreter_rounding.py)."""
    seed = fresh_seed()
    D, H, k = 32, 2, 13
    scene = make_scene(seed, B=1, M=6, N=40, D=D, G=G, dtype=torch.float32, pose_dtype=torch.float32,
                       kv_invalid_frac=0.1)
    params = make_params(seed, D, dtype=torch.float32)
    fast = load_params(kk.KnarpeAttention(D, H, backend="triton"), params)
    ref = load_params(kk.KnarpeAttention(D, H, backend="reference"), params)
    ref64 = load_params(kk.KnarpeAttention(D, H, backend="reference").double(), params)
    knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"], backend="reference")
    poses = (scene["q_pose"], scene["kv_pose"])
    with torch.no_grad():
        expect = ref64(scene["q"].double(), scene["kv"].double(), *poses, knn=knn)
    q = scene["q"].clone().requires_grad_(grad)
    with torch.set_grad_enabled(grad), torch.autocast("cpu", dtype=torch.bfloat16):
        got = fast(q, scene["kv"], *poses, knn=knn)
        want = ref(q, scene["kv"], *poses, knn=knn)
    assert got.dtype == want.dtype == torch.bfloat16
    err, ref_err = rel_err(got.detach(), expect), rel_err(want.detach(), expect)
    assert ref_err > 0 and err <= 1.5 * ref_err and err <= 1e-2, f"kernel {err:.2e}, reference {ref_err:.2e}, seed={seed}"


def test_non_contiguous_inputs():
    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=6, N=15, D=32, dtype=torch.float32, pose_dtype=torch.float32)
    ref, fast = _modules(32, 2, None, True, torch.float32, seed)
    q = scene["q"].transpose(0, 1).contiguous().transpose(0, 1)  # strided view
    kv = torch.cat([scene["kv"], scene["kv"]], dim=-1)[..., ::2]  # stride 2 in the feature dim
    qp = torch.cat([scene["q_pose"], scene["q_pose"]], dim=-1)[..., :3]
    assert not (q.is_contiguous() and kv.is_contiguous() and qp.is_contiguous())
    with torch.no_grad():
        out = fast(q, kv, qp, scene["kv_pose"], 4)
        expect = ref(q.double(), kv.double(), qp, scene["kv_pose"], 4)
    assert rel_err(out, expect) <= 1e-5, f"seed={seed}"


def test_empty_sizes():
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    with torch.no_grad():
        for M, N in [(0, 5), (4, 0), (0, 0)]:
            out, (idx, masked) = fast(torch.randn(2, M, 32), torch.randn(2, N, 32), torch.randn(2, M, 3),
                                      torch.randn(2, N, 3), 3, return_knn=True)
            assert out.shape == (2, M, 32) and idx.shape == (2, M, 3)
            assert torch.all(out == 0) and bool(masked.all())


def test_non_finite_poses_stay_in_range_and_are_masked():
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=5, N=20, D=32, dtype=torch.float32, pose_dtype=torch.float32)
    kv_pose = scene["kv_pose"].clone()
    kv_pose[0, 3] = float("nan")
    kv_pose[0, 7, 0] = float("inf")
    q_pose = scene["q_pose"].clone()
    q_pose[0, 2] = float("nan")
    kv = scene["kv"].clone()
    kv[0, 3] = float("nan")  # a key that must never be read into the result
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    with torch.no_grad():
        out, (idx, masked) = fast(scene["q"], kv, q_pose, kv_pose, 6, return_knn=True)
    assert int(idx.min()) >= 0 and int(idx.max()) < 20
    assert bool(masked[0, 2].all()) and torch.all(out[0, 2] == 0)
    chosen = idx[~masked]
    assert not bool(((chosen == 3) | (chosen == 7)).any())
    assert bool(torch.isfinite(out).all()), f"seed={seed}"


def test_out_of_range_reused_indices_never_read_outside():
    """A user-supplied selection with garbage indices must not read outside kv."""
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    q, kv = torch.randn(1, 3, 32), torch.randn(1, 8, 32)
    idx = torch.tensor([[[0, 100, -5], [7, 7, 7], [2, 3, 4]]])
    masked = torch.zeros_like(idx, dtype=torch.bool)
    with torch.no_grad():
        out = fast(q, kv, torch.randn(1, 3, 3), torch.randn(1, 8, 3), knn=(idx, masked))
    assert bool(torch.isfinite(out).all())


def test_heads_kernel_and_tensor_core_kernel_agree(monkeypatch):
    """G = 1 runs the heads kernel by default; the tensor-core kernel computes the same core."""
    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=9, N=30, D=64, G=None, dtype=torch.float32, kv_invalid_frac=0.2)
    m = kk.KnarpeAttention(64, 4, backend="triton")
    knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], 11, kv_invalid=scene["kv_invalid"], backend="reference")
    with torch.no_grad():
        heads = m(scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], knn=knn)
        monkeypatch.setattr(attention_fwd, "HEADS_KERNEL", False)
        dots = m(scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], knn=knn)
    assert rel_err(heads, dots) <= 1e-5, f"seed={seed}"


def test_cached_weight_derivatives_follow_weight_changes():
    """Inference calls reuse casts/permutations of the weights; an in-place update, a dtype change
    or a new weight tensor must never see a stale copy."""
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=6, N=15, D=32, G=None, dtype=torch.float32)
    m = kk.KnarpeAttention(32, 2, backend="triton")
    ref = kk.KnarpeAttention(32, 2, backend="reference")
    args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], 5)
    with torch.no_grad():
        m(*args)
        for step in range(3):
            for p in m.parameters():
                p.mul_(0.9).add_(0.05 * step)  # in place: the version counter moves
            ref.load_state_dict(m.state_dict())
            assert rel_err(m(*args), ref(*args)) <= 1e-5, f"step {step} seed={seed}"
        m.load_state_dict(kk.KnarpeAttention(32, 2).state_dict())  # copy_ into the same tensors
        ref.load_state_dict(m.state_dict())
        assert rel_err(m(*args), ref(*args)) <= 1e-5, f"seed={seed}"
        # new bias objects beside the same weights (the epilogue's bias columns depend on both)
        m.out_proj_bias = torch.nn.Parameter(torch.randn_like(m.out_proj_bias))
        m.mlp_rpe.bias = torch.nn.Parameter(torch.randn_like(m.mlp_rpe.bias))
        ref.load_state_dict(m.state_dict())
        assert rel_err(m(*args), ref(*args)) <= 1e-5, f"seed={seed}"
        with torch.autocast("cpu", dtype=torch.bfloat16):
            m(*args)
            m.in_proj_bias = torch.nn.Parameter(torch.randn_like(m.in_proj_bias))  # qhat's folded bias
            ref.load_state_dict(m.state_dict())
            assert rel_err(m(*args).float(), ref(*args).float()) <= 2e-2, f"seed={seed}"
        m.double()  # new tensors
        ref.double()
        ref.load_state_dict(m.state_dict())
        a64 = tuple(t.double() if t.is_floating_point() else t for t in args[:4]) + (5,)
        assert rel_err(m(*a64), ref(*a64)) <= 1e-10, f"seed={seed}"


def test_derived_cache_entries_go_with_their_weight():
    """The cache is keyed by identity: a freed weight's entry goes at once, so a new tensor that
    reuses its id (CPython reuses them) never reads another tensor's derived copy."""
    from knarpe_kernels import derived as D

    made = []

    def doubled(w):
        made.append(1)
        return w * 2

    with torch.no_grad():
        w = torch.ones(4)
        D.derived(w, "doubled", lambda: doubled(w))
        assert torch.equal(D.derived(w, "doubled", lambda: doubled(w)), torch.full((4,), 2.0))
        assert len(made) == 1  # the second call read the cache
        key = id(w)
        assert key in D._CACHE
        del w
        assert key not in D._CACHE
        for value in range(20):
            v = torch.full((4,), float(value))
            assert torch.equal(D.derived(v, "doubled", lambda: doubled(v)), torch.full((4,), 2.0 * value))
            del v
        assert len(made) == 21


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_pinned_derived_tensors_are_read_by_a_capture_and_refreshed_in_place(monkeypatch, precision):
    """hptr.graphs / bench capture: the weight-derived tensors of the warm-up are read, not
    recomputed, and refreshed in place (same storage) after an in-place weight update."""
    from benchmarks.host_time import simulated_capture
    from knarpe_kernels.derived import DerivedPins, derived, pinned_for_capture

    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=6, N=15, D=32, G=None, dtype=torch.float32)
    m = kk.KnarpeAttention(32, 2, backend="triton")
    ref = kk.KnarpeAttention(32, 2, backend="reference")
    args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], 5)
    bound = 1e-5 if precision == "fp32" else 2e-2

    def call(module):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            return module(*args).float()

    pins = DerivedPins()
    with torch.no_grad():
        warm = call(m)  # the warm-up: fills the cache
        with monkeypatch.context() as patch, simulated_capture():
            reorders = []
            real_reorder = attention_fwd.to_internal_rpe_order
            patch.setattr(attention_fwd, "to_internal_rpe_order", lambda w: reorders.append(1) or real_reorder(w))
            with pinned_for_capture(pins):
                captured = call(m)
            assert not reorders and len(pins) >= 5, "the capture recomputed the derived tensors"
            assert torch.equal(captured, warm)
            storages = [t.untyped_storage().data_ptr() for t, _ in pins.tensors()]
            assert pins.refresh() == 0
            for step in range(2):
                for p in m.parameters():
                    p.mul_(0.9).add_(0.05 * (step + 1))
                assert pins.refresh() > 0
                # each pin holds what its weight now gives, in the storage the graph reads
                for (tensor, make), ptr in zip(pins.tensors(), storages):
                    assert tensor.untyped_storage().data_ptr() == ptr
                    assert torch.equal(tensor, make()), f"step {step} seed={seed}"
            assert pins.refresh() == 0
            # a replay reads the refreshed pins (the cache's tensors again): the new weights' function
            reorders.clear()
            with pinned_for_capture(DerivedPins()) as replay:
                got = call(m)
            assert not reorders and len(replay) == len(pins)
            ref.load_state_dict(m.state_dict())
            assert rel_err(got, call(ref)) <= bound, f"seed={seed}"
        m.in_proj_weight.data = m.in_proj_weight.data.clone()  # new storage: no graph can follow
        with pytest.raises(RuntimeError, match="capture again"):
            pins.refresh()
    with pytest.raises(TypeError, match="DerivedPins"):
        with pinned_for_capture(None):
            pass
    # a capture with nothing cached recomputes (the plain-capture behaviour) and pins nothing
    fresh = DerivedPins()
    with simulated_capture(), torch.no_grad():
        with pinned_for_capture(fresh):
            derived(torch.ones(3), "never-cached", lambda: torch.zeros(3))
    assert len(fresh) == 0


def test_autotune_never_picks_the_16_wide_variant_on_tensor_cores(monkeypatch):
    """The BLOCK_K = 16 compilations are wrong on sm_90 when the dots run on the tensor cores:
    bf16/fp16 (H100, perf-notes v2), tf32 and 3xTF32 fp32 (H200, session 24). "ieee" fp32 and
    fp64 dots (FMA units) keep every BLOCK_K but no 4-warp config (they spill KBs on sm_90);
    fixed configs are raised the same way."""
    import triton

    prune = attention_fwd.prune_tile_configs("q_ptr")
    configs = [triton.Config({"BLOCK_K": bk}, num_warps=w) for bk in (16, 32) for w in (4, 8)]
    tensor_cores = [(torch.bfloat16, "tf32"), (torch.float16, "tf32"), (torch.float32, "tf32"),
                    (torch.float32, "tf32x3")]
    for dtype, precision in tensor_cores:
        kept = prune(configs, {"q_ptr": torch.empty(1, dtype=dtype)}, DOT_PRECISION=precision)
        assert kept and all(c.kwargs["BLOCK_K"] >= 32 for c in kept), (dtype, precision)
    for dtype in (torch.float32, torch.float64):
        kept = prune(configs, {"q_ptr": torch.empty(1, dtype=dtype)}, DOT_PRECISION="ieee")
        assert kept == [c for c in configs if c.num_warps == 8], dtype
    four = [c for c in configs if c.num_warps == 4]
    assert prune(four, {"q_ptr": torch.empty(1, dtype=torch.float32)}, DOT_PRECISION="ieee") == four  # never none
    monkeypatch.setattr(attention_fwd, "interpreter_on", lambda: False)
    fixed = dict(BLOCK_K=16, num_warps=8)
    for dtype, precision in tensor_cores:
        assert attention_fwd.tensor_core_config(fixed, dtype, precision) == dict(BLOCK_K=32, num_warps=8)
    assert attention_fwd.tensor_core_config(fixed, torch.float32, "ieee") == fixed
    monkeypatch.setattr(attention_fwd, "interpreter_on", lambda: True)  # exact dots: its own config
    assert attention_fwd.tensor_core_config(fixed, torch.bfloat16, "tf32") == fixed


def test_fp32_dots_are_ieee_unless_asked(monkeypatch):
    """fp32 tensor-core kernels use "ieee" dots on the GPU (tf32 / 3xTF32 gave rel err 0.63 on the
    H200, session 24), whatever torch's tf32 switch says; FP32_TENSOR_CORE_DOTS brings them back
    for A/B runs. 16-bit inputs are unaffected, fp64 is always "ieee"."""
    monkeypatch.setattr(attention_fwd, "interpreter_on", lambda: False)
    tf32 = torch.backends.cuda.matmul.allow_tf32
    try:
        for allow in (False, True):
            torch.backends.cuda.matmul.allow_tf32 = allow
            assert attention_fwd._dot_precision(torch.float32) == "ieee"
            assert attention_fwd._dot_precision(torch.float64) == "ieee"
        monkeypatch.setattr(attention_fwd, "FP32_TENSOR_CORE_DOTS", True)
        assert attention_fwd._dot_precision(torch.float32) == "tf32"
        torch.backends.cuda.matmul.allow_tf32 = False
        assert attention_fwd._dot_precision(torch.float32) == "tf32x3"
        assert attention_fwd._dot_precision(torch.float64) == "ieee"
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32


def test_heads_kernel_compile_failure_falls_back_to_the_tensor_core_kernel(monkeypatch):
    """A compiler refusal of the heads kernels costs speed, not the call: forward and backward
    use the tensor-core kernels, the reason is logged and kept, results stay right."""
    from triton.compiler.errors import CompilationError

    from knarpe_kernels.triton import attention_bwd

    class Refuses:
        def __getitem__(self, grid):
            def run(*args, **kwargs):
                raise CompilationError(None, None, "refused for the test")
            return run

    monkeypatch.setattr(attention_fwd, "_knarpe_fwd_heads_jit", Refuses())
    monkeypatch.setattr(attention_bwd, "_bwd_heads_jit", Refuses())
    monkeypatch.setattr(attention_fwd, "HEADS_KERNEL_FAILED", {})
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=5, N=14, D=32, G=None, dtype=torch.float32)
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    ref = kk.KnarpeAttention(32, 2, backend="reference")
    ref.load_state_dict(fast.state_dict())
    q = scene["q"].clone().requires_grad_()
    out = fast(q, scene["kv"], scene["q_pose"], scene["kv_pose"], 4)
    out.square().sum().backward()
    q_ref = scene["q"].clone().requires_grad_()
    expect = ref(q_ref, scene["kv"], scene["q_pose"], scene["kv_pose"], 4)
    expect.square().sum().backward()
    assert rel_err(out.detach(), expect.detach()) <= 1e-5 and rel_err(q.grad, q_ref.grad) <= 1e-4, f"seed={seed}"
    kinds = {kind for kind, _ in attention_fwd.HEADS_KERNEL_FAILED}
    assert kinds == {"forward", "backward"}
    assert all("refused for the test" in r for r in attention_fwd.HEADS_KERNEL_FAILED.values())


# (the layout refused, whether v38's compact-first fp32 backward is on, the calls' launches in
# order as (kind, COMPACT), the refusals remembered as (kind, COMPACT))
TOO_BIG_CASES = [
    ("block_diagonal", False, [("forward", False), ("forward", True), ("backward", False), ("backward", True),
                               ("forward", True), ("backward", True)], {("forward", False), ("backward", False)}),
    ("compact_v38", True, [("forward", False), ("backward", True), ("backward", False),
                           ("forward", False), ("backward", False)], {("backward", True)}),
]


@pytest.mark.parametrize("refused,compact_first,expect_launched,expect_refused", TOO_BIG_CASES,
                         ids=[c[0] for c in TOO_BIG_CASES])
def test_tensor_core_kernel_too_big_for_the_gpu_falls_back_to_smaller_variants(
        refused, compact_first, expect_launched, expect_refused, monkeypatch):
    """A tensor-core variant that needs more shared memory than the GPU has (Triton raises
    OutOfResources when it loads the kernel) costs speed, not the call: the launch moves on to
    the next layout, remembers the refusal per launch key, and stays right (G = 6). Block-diagonal
    refused: forward and backward move on to compact. Compact refused: v38's fp32 backward, which
    tries compact first, moves on to block-diagonal; the forward never tries compact."""
    from triton.runtime.errors import OutOfResources

    from knarpe_kernels.triton import attention_bwd

    launched = []
    too_big = (False,) if refused == "block_diagonal" else (True,)
    needed = 400 * 1024

    class TooBig:
        def __init__(self, kernel, kind):
            self.kernel, self.kind = kernel, kind

        def __getitem__(self, grid):
            def run(*args, **kwargs):
                launched.append((self.kind, kwargs["COMPACT"]))
                if kwargs["COMPACT"] in too_big:
                    raise OutOfResources(needed, 227 * 1024, "shared memory")
                return self.kernel[grid](*args, **kwargs)
            return run

    monkeypatch.setattr(attention_fwd, "_knarpe_fwd_jit", TooBig(attention_fwd._knarpe_fwd_jit, "forward"))
    monkeypatch.setattr(attention_bwd, "_bwd_query_jit", TooBig(attention_bwd._bwd_query_jit, "backward"))
    monkeypatch.setattr(attention_fwd, "TENSOR_CORE_TOO_BIG", {})
    monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", False)
    monkeypatch.setattr(attention_fwd, "COMPACT_FP32_BACKWARD", compact_first)
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=4, N=15, D=32, G=6, dtype=torch.float32)
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    ref = kk.KnarpeAttention(32, 2, backend="reference")
    ref.load_state_dict(fast.state_dict())
    grads = []
    for module in (fast, ref, fast):  # the second triton call skips the refused variant
        q = scene["q"].clone().requires_grad_()
        out = module(q, scene["kv"], scene["q_pose"], scene["kv_pose"], 5)
        out.square().sum().backward()
        grads.append((out.detach(), q.grad))
    for got in (grads[0], grads[2]):
        assert rel_err(got[0], grads[1][0]) <= 1e-5 and rel_err(got[1], grads[1][1]) <= 1e-4, f"seed={seed}"
    assert launched == expect_launched
    precision = attention_fwd._dot_precision(torch.float32)
    assert {(kind, variant) for kind, _, variant in attention_fwd.TENSOR_CORE_TOO_BIG} == {
        (kind, (compact, precision)) for kind, compact in expect_refused}
    assert all(f"Required: {needed}" in why for why in attention_fwd.TENSOR_CORE_TOO_BIG.values())


@pytest.mark.parametrize("refusal", ["shared_memory", "compiler"])
def test_module_trains_when_no_tensor_core_variant_fits(refusal, monkeypatch):
    """End to end through KnarpeAttention (G = 6, training with autograd): when every tensor-core
    launch is over the GPU's shared memory, or Triton cannot compile it (session 48: the fp64
    forward on sm_90, "PassManager::run failed"), the layer still gives the reference's output and
    gradients (its core runs through the torch reference)."""
    from triton.runtime.errors import OutOfResources

    from knarpe_kernels.triton import attention_bwd

    class NeverFits:
        def __getitem__(self, grid):
            def run(*args, **kwargs):
                if refusal == "compiler":
                    raise RuntimeError("PassManager::run failed")
                raise OutOfResources(120 * 1024, 99 * 1024, "shared memory")
            return run

    monkeypatch.setattr(attention_fwd, "_knarpe_fwd_jit", NeverFits())
    monkeypatch.setattr(attention_bwd, "_bwd_query_jit", NeverFits())
    monkeypatch.setattr(attention_fwd, "TENSOR_CORE_TOO_BIG", {})
    monkeypatch.setattr(attention_fwd, "TORCH_CORE_FALLBACK", {})
    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=3, N=13, D=32, G=6, dtype=torch.float32, kv_invalid_frac=0.2)
    fast = kk.KnarpeAttention(32, 2, backend="triton")
    ref = kk.KnarpeAttention(32, 2, backend="reference")
    ref.load_state_dict(fast.state_dict())
    results = []
    for module in (fast, ref):
        q = scene["q"].clone().requires_grad_()
        out = module(q, scene["kv"], scene["q_pose"], scene["kv_pose"], 5, kv_invalid=scene["kv_invalid"])
        out.square().sum().backward()
        results.append((out.detach(), q.grad, module.in_proj_weight.grad))
    for name, a, b in zip(("out", "q.grad", "in_proj_weight.grad"), *results):
        assert torch.isfinite(a).all() and rel_err(a, b) <= 1e-5, f"{name}: {rel_err(a, b):.2e} seed={seed}"
    assert {kind for kind, _ in attention_fwd.TORCH_CORE_FALLBACK} == {"forward", "backward"}


def test_forward_variant_order(monkeypatch):
    """v39's order: compact first only for 16-bit inputs at G > 1; G = 1, fp32 and fp64 keep the
    configured order; the switch (bench_ab's "whole+pre-v39") restores it."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from benchmarks.bench_ab import FP32_ONLY, VARIANT_KNOBS, kernel_knobs

    monkeypatch.setattr(attention_fwd, "interpreter_on", lambda: False)
    monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", False)
    monkeypatch.setattr(attention_fwd, "FP32_TENSOR_CORE_DOTS", False)
    for dtype in (torch.bfloat16, torch.float16):
        assert attention_fwd.forward_variants(6, 256, 4, dtype) == ((True, "tf32"), (False, "tf32"))
        assert attention_fwd.forward_variants(1, 256, 4, dtype) == ((False, "tf32"), (True, "tf32"))
        assert attention_fwd.forward_variants(6, 48, 4, dtype) == ((False, "tf32"),)  # no compact
    for dtype in (torch.float32, torch.float64):
        assert attention_fwd.forward_variants(6, 256, 4, dtype) == ((False, "ieee"), (True, "ieee"))
    with kernel_knobs(VARIANT_KNOBS["whole+pre-v39"]):  # bench_ab's A/B variant: v39 off
        assert attention_fwd.forward_variants(6, 256, 4, torch.bfloat16) == ((False, "tf32"), (True, "tf32"))
        assert attention_fwd.GROUP_SPLIT_PROGRAMS_PER_SM == 4
    assert attention_fwd.COMPACT_16BIT_FORWARD and "whole+pre-v39" not in FP32_ONLY


def test_split_rule_keeps_whole_lists_once_rows_fill_the_gpu(monkeypatch):
    """v39: graph mode splits G > 1 lists only while B * M rows give fewer than 3 programs per SM
    (132 SMs: 64 agents 6 splits of 64 slots, anchor-to-all B = 3 3 splits, 512 agents whole
    lists), forward and backward alike; G = 1 keeps 4 per SM (512 rows: 2 splits)."""
    from knarpe_kernels.triton import attention_bwd

    monkeypatch.setattr(attention_fwd, "_sm_count", lambda device: 132)
    monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", None)
    cuda = torch.device("cuda")
    plan = lambda B, M, G=6: attention_fwd.split_plan(B, M, 360, cuda, None, G)  # noqa: E731
    assert plan(1, 64) == (6, 64)
    assert plan(3, 64) == (3, 128)
    assert plan(1, 256) == (2, 192)
    assert plan(1, 512) == (1, 384)
    assert plan(3, 512) == (1, 384)
    assert plan(1, 512, G=1) == (2, 192)
    assert attention_fwd.split_plan(1, 40, 72, cuda, None) == (3, 32)  # enhance-TL keeps its splits
    assert attention_fwd.split_plan(1, 512, 144, cuda, None) == (2, 96)  # the 512-agent G = 1 layers too
    for B, M in ((1, 64), (1, 512)):
        assert attention_bwd.heads_backward_splits(B, M, 360, cuda, 6)[0] == plan(B, M)[0]
    monkeypatch.setattr(attention_fwd, "graph_mode_on", lambda: True)  # inside graph_mode()
    assert attention_fwd.split_count(1, 512, 360, cuda, 6) == (1, 384)
    assert attention_fwd.split_count(1, 512, 360, cuda) == (2, 192)


def test_tensor_core_variant_order_and_the_error_when_none_fits(monkeypatch):
    """fp32: "ieee" block-diagonal, then compact; with FP32_TENSOR_CORE_DOTS 3xTF32 block-diagonal,
    compact, compact with FMA dots; 16-bit:
    no FMA fallback; d_head that the compact layout cannot take: none. When nothing fits, the
    error (which the launchers turn into the torch fallback) names every variant's need."""
    from triton.runtime.errors import OutOfResources

    monkeypatch.setattr(attention_fwd, "interpreter_on", lambda: False)
    monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", False)
    assert attention_fwd.tensor_core_variants(256, 4, torch.float32) == ((False, "ieee"), (True, "ieee"))
    monkeypatch.setattr(attention_fwd, "FP32_TENSOR_CORE_DOTS", True)  # the A/B runs' tensor-core fp32
    tf32 = torch.backends.cuda.matmul.allow_tf32  # a property of torch's cuBLAS module: set and restore
    try:
        torch.backends.cuda.matmul.allow_tf32 = False
        assert attention_fwd.tensor_core_variants(256, 4, torch.float32) == (
            (False, "tf32x3"), (True, "tf32x3"), (True, "ieee"))
        assert attention_fwd.tensor_core_variants(256, 4, torch.bfloat16) == ((False, "tf32"), (True, "tf32"))
        assert attention_fwd.tensor_core_variants(48, 4, torch.float32) == ((False, "tf32x3"), (False, "ieee"))
        monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", True)
        assert attention_fwd.tensor_core_variants(256, 4, torch.float32) == ((True, "tf32x3"), (True, "ieee"))
        torch.backends.cuda.matmul.allow_tf32 = True
        assert attention_fwd.tensor_core_variants(256, 4, torch.float32) == ((True, "tf32"),)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32

    monkeypatch.setattr(attention_fwd, "TENSOR_CORE_TOO_BIG", {})
    tried = []

    def never_fits(compact, precision):
        tried.append((compact, precision))
        raise OutOfResources(300_000 if compact else 400_000, 232_448, "shared memory")

    variants = ((False, "tf32x3"), (True, "tf32x3"))
    for _ in range(2):
        with pytest.raises(attention_fwd.NoTensorCoreVariantFits,
                           match=r"no variant of the backward.*Required: 400000.*Required: 300000"):
            attention_fwd.launch_tensor_core("backward", ("key",), variants, never_fits)
    assert tried == list(variants), "refused variants are not tried again for the same key"
    assert attention_fwd.launch_tensor_core("backward", ("other",), variants[1:], lambda c, p: None) == variants[1]

    # a variant Triton cannot compile is passed over like one that does not fit; other errors
    # (a CUDA error, a bug) propagate
    def compact_only(compact, precision):
        if not compact:
            raise RuntimeError("PassManager::run failed")

    assert attention_fwd.launch_tensor_core("forward", ("compiler",), variants, compact_only) == variants[1]
    assert "does not compile" in attention_fwd.TENSOR_CORE_TOO_BIG[("forward", ("compiler",), variants[0])]

    def cuda_error(compact, precision):
        raise RuntimeError("CUDA error: an illegal memory access was encountered")

    with pytest.raises(RuntimeError, match="illegal memory access"):
        attention_fwd.launch_tensor_core("forward", ("cuda error",), variants, cuda_error)


def test_autotune_off_launches_one_fixed_verified_config(monkeypatch):
    """KNARPE_AUTOTUNE=0: the plain jit kernel with a fixed config (never the 16-wide variant for
    16-bit inputs); the interpreter keeps its own config whatever the variable says."""
    tuned, jit = object(), object()
    monkeypatch.setenv("KNARPE_AUTOTUNE", "0")
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    assert attention_fwd.pick_kernel(tuned, jit, {"i": 1}, {"f": 1}) == (jit, {"f": 1})
    monkeypatch.setenv("KNARPE_AUTOTUNE", "1")
    assert attention_fwd.pick_kernel(tuned, jit, {"i": 1}, {"f": 1}) == (tuned, {})
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    assert attention_fwd.pick_kernel(tuned, jit, {"i": 1}, {"f": 1}) == (jit, {"i": 1})
    for dtype in (torch.bfloat16, torch.float16):
        assert attention_fwd.fixed_fwd_config(dtype)["BLOCK_K"] >= 32


def test_neighbour_lists_split_inside_graph_mode_only(monkeypatch):
    """SPLITS = 1 (the default) keeps whole lists in eager calls and in a plain capture (which
    then launches the kernels its eager warm-up compiled); inside knarpe_kernels.graph_mode
    (warm-up and capture of hptr.graphs) the heuristic splits them: the merge's launches are paid
    once there. HPTR's anchor decoder on a 132-SM card: 64 queries x 360 neighbours -> 6 splits
    of 64 slots (384 programs)."""
    cuda = torch.device("cuda")
    monkeypatch.setattr(attention_fwd, "_sm_count", lambda device: 132)
    monkeypatch.setattr(torch.cuda, "is_current_stream_capturing", lambda: True)  # ignored now
    assert attention_fwd.split_count(1, 64, 360, cuda) == (1, 384)
    with kk.graph_mode():
        assert attention_fwd.split_count(1, 64, 360, cuda) == (6, 64)
        assert attention_fwd.split_count(1, 1024, 36, cuda) == (1, 32 * 2)  # enough programs: whole lists
        assert attention_fwd.split_count(1, 64, 360, torch.device("cpu")) == (1, 384)  # the interpreter: never
        with kk.graph_mode(False):
            assert attention_fwd.split_count(1, 64, 360, cuda) == (1, 384)
        assert attention_fwd.split_count(1, 64, 360, cuda) == (6, 64)  # restored on exit
        monkeypatch.setattr(attention_fwd, "SPLIT_IN_GRAPHS", False)
        assert attention_fwd.split_count(1, 64, 360, cuda) == (1, 384)
    assert attention_fwd.split_count(1, 64, 360, cuda) == (1, 384)
    monkeypatch.setattr(attention_fwd, "SPLITS", 3)  # a forced count holds everywhere
    assert attention_fwd.split_count(1, 64, 360, cuda)[0] == 3
