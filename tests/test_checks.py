"""Bad input: every mistake raises ValueError/TypeError whose message names the argument."""

from __future__ import annotations

import pytest
import torch

import knarpe_kernels as kk
from knarpe_kernels import encoding
from helpers import fresh_seed, functional_weights, make_params, make_scene

B, M, N, D, H = 2, 3, 4, 16, 2
META = torch.device("meta")


@pytest.fixture
def scene():
    seed = fresh_seed()
    sc = make_scene(seed, B=B, M=M, N=N, D=D, dtype=torch.float32, pose_dtype=torch.float32)
    sc["seed"] = seed
    return sc


@pytest.fixture
def module():
    return kk.KnarpeAttention(D, H, backend="reference")


def base_kwargs(sc):
    return dict(q=sc["q"], kv=sc["kv"], q_pose=sc["q_pose"], kv_pose=sc["kv_pose"], k=3)


def good_knn(sc):
    return kk.knn_select(sc["q_pose"], sc["kv_pose"], 3)


# (id, function of the scene -> overrides, exception, regex on the message)
FORWARD_CASES = [
    # batch / token / feature sizes
    ("kv_batch", lambda s: dict(kv=torch.randn(B + 1, N, D)), ValueError, r"^kv\b.*batch"),
    ("q_pose_batch", lambda s: dict(q_pose=torch.randn(B + 1, M, 3)), ValueError, r"^q_pose\b.*batch"),
    ("kv_pose_batch", lambda s: dict(kv_pose=torch.randn(B + 1, N, 3)), ValueError, r"^kv_pose\b.*batch"),
    ("q_pose_count", lambda s: dict(q_pose=torch.randn(B, M + 1, 3)), ValueError, r"^q_pose\b"),
    ("kv_pose_count", lambda s: dict(kv_pose=torch.randn(B, N + 1, 3)), ValueError, r"^kv_pose\b"),
    ("q_D", lambda s: dict(q=torch.randn(B, M, D + 8)), ValueError, r"^q\b.*feature size"),
    ("kv_D", lambda s: dict(kv=torch.randn(B, N, D - 8)), ValueError, r"^kv\b.*feature size"),
    ("q_G_D", lambda s: dict(q=torch.randn(B, M, 2, D + 1)), ValueError, r"^q\b"),
    ("q_2d", lambda s: dict(q=torch.randn(M, D)), ValueError, r"^q\b"),
    ("q_5d", lambda s: dict(q=torch.randn(B, M, 1, 1, D)), ValueError, r"^q\b"),
    ("kv_4d", lambda s: dict(kv=torch.randn(B, 1, N, D)), ValueError, r"^kv\b"),
    ("q_not_tensor", lambda s: dict(q=s["q"].tolist()), TypeError, r"^q\b"),
    # k
    ("k_zero", lambda s: dict(k=0), ValueError, r"^k\b"),
    ("k_negative", lambda s: dict(k=-2), ValueError, r"^k\b"),
    ("k_float", lambda s: dict(k=3.0), TypeError, r"^k\b"),
    ("k_str", lambda s: dict(k="3"), TypeError, r"^k\b"),
    ("k_bool", lambda s: dict(k=True), TypeError, r"^k\b"),
    ("k_tensor", lambda s: dict(k=torch.tensor(3)), TypeError, r"^k\b"),
    ("k_none_without_knn", lambda s: dict(k=None), ValueError, r"^k\b.*knn"),
    # poses
    ("q_pose_xy_only", lambda s: dict(q_pose=s["q_pose"][..., :2]), ValueError, r"^q_pose\b"),
    ("kv_pose_4", lambda s: dict(kv_pose=torch.randn(B, N, 4)), ValueError, r"^kv_pose\b"),
    ("q_pose_2d", lambda s: dict(q_pose=s["q_pose"][0]), ValueError, r"^q_pose\b"),
    ("q_pose_int", lambda s: dict(q_pose=s["q_pose"].long()), TypeError, r"^q_pose\b"),
    ("kv_pose_int", lambda s: dict(kv_pose=s["kv_pose"].int()), TypeError, r"^kv_pose\b"),
    ("kv_pose_bool", lambda s: dict(kv_pose=s["kv_pose"] > 0), TypeError, r"^kv_pose\b"),
    ("q_pose_list", lambda s: dict(q_pose=s["q_pose"].tolist()), TypeError, r"^q_pose\b"),
    # masks
    ("kv_invalid_uint8", lambda s: dict(kv_invalid=torch.zeros(B, N, dtype=torch.uint8)), TypeError, r"^kv_invalid\b"),
    ("kv_invalid_float", lambda s: dict(kv_invalid=torch.zeros(B, N)), TypeError, r"^kv_invalid\b"),
    ("q_invalid_int", lambda s: dict(q_invalid=torch.zeros(B, M, dtype=torch.int64)), TypeError, r"^q_invalid\b"),
    ("kv_invalid_shape", lambda s: dict(kv_invalid=torch.zeros(B, N + 1, dtype=torch.bool)), ValueError,
     r"^kv_invalid\b"),
    ("kv_invalid_3d", lambda s: dict(kv_invalid=torch.zeros(B, N, 1, dtype=torch.bool)), ValueError, r"^kv_invalid\b"),
    ("q_invalid_shape", lambda s: dict(q_invalid=torch.zeros(B, N, dtype=torch.bool)), ValueError, r"^q_invalid\b"),
    ("q_invalid_list", lambda s: dict(q_invalid=[[False] * M] * B), TypeError, r"^q_invalid\b"),
    # dist_limit
    ("dist_limit_shape_B", lambda s: dict(dist_limit=torch.ones(B)), ValueError, r"^dist_limit\b"),
    ("dist_limit_shape_BM1", lambda s: dict(dist_limit=torch.ones(B, M, 1)), ValueError, r"^dist_limit\b"),
    ("dist_limit_shape_BN", lambda s: dict(dist_limit=torch.ones(B, N)), ValueError, r"^dist_limit\b"),
    ("dist_limit_int_tensor", lambda s: dict(dist_limit=torch.ones(B, M, dtype=torch.int64)), TypeError,
     r"^dist_limit\b"),
    ("dist_limit_bool", lambda s: dict(dist_limit=True), TypeError, r"^dist_limit\b"),
    ("dist_limit_str", lambda s: dict(dist_limit="5"), TypeError, r"^dist_limit\b"),
    # devices ('meta' stands in for a second device)
    ("kv_meta", lambda s: dict(kv=s["kv"].to(META)), ValueError, r"\bkv\b.*meta"),
    ("q_pose_meta", lambda s: dict(q_pose=s["q_pose"].to(META)), ValueError, r"\bq_pose\b"),
    ("kv_pose_meta", lambda s: dict(kv_pose=s["kv_pose"].to(META)), ValueError, r"\bkv_pose\b"),
    ("kv_invalid_meta", lambda s: dict(kv_invalid=torch.zeros(B, N, dtype=torch.bool, device=META)), ValueError,
     r"\bkv_invalid\b"),
    ("q_invalid_meta", lambda s: dict(q_invalid=torch.zeros(B, M, dtype=torch.bool, device=META)), ValueError,
     r"\bq_invalid\b"),
    ("dist_limit_meta", lambda s: dict(dist_limit=torch.ones(B, M, device=META)), ValueError, r"\bdist_limit\b"),
    ("inputs_meta_params_cpu", lambda s: {n: s[n].to(META) for n in ("q", "kv", "q_pose", "kv_pose")}, ValueError,
     r"\bparameters\b"),
    # dtypes
    ("q_int", lambda s: dict(q=s["q"].long()), TypeError, r"^q\b.*floating"),
    ("kv_int", lambda s: dict(kv=s["kv"].int()), TypeError, r"^kv\b.*floating"),
    ("q_kv_dtype", lambda s: dict(kv=s["kv"].double()), TypeError, r"^q and kv\b"),
    ("q_kv_vs_params", lambda s: dict(q=s["q"].double(), kv=s["kv"].double()), TypeError, r"^q/kv dtype"),
    ("q_kv_bf16_vs_params", lambda s: dict(q=s["q"].bfloat16(), kv=s["kv"].bfloat16()), TypeError, r"^q/kv dtype"),
    # reused selections
    ("knn_tensor", lambda s: dict(knn=good_knn(s)[0]), TypeError, r"^knn\b"),
    ("knn_triple", lambda s: dict(knn=good_knn(s) + (None,)), TypeError, r"^knn\b"),
    ("knn_idx_float", lambda s: dict(knn=(good_knn(s)[0].float(), good_knn(s)[1])), TypeError, r"^knn idx\b"),
    ("knn_idx_list", lambda s: dict(knn=(good_knn(s)[0].tolist(), good_knn(s)[1])), TypeError, r"^knn idx\b"),
    ("knn_idx_shape", lambda s: dict(knn=(good_knn(s)[0][:, :-1], good_knn(s)[1][:, :-1])), ValueError,
     r"^knn idx\b"),
    ("knn_idx_2d", lambda s: dict(knn=(good_knn(s)[0][0], good_knn(s)[1][0])), ValueError, r"^knn idx\b"),
    ("knn_idx_k0", lambda s: dict(k=None, knn=(good_knn(s)[0][..., :0], good_knn(s)[1][..., :0])), ValueError,
     r"^knn idx\b"),
    ("knn_masked_int", lambda s: dict(knn=(good_knn(s)[0], good_knn(s)[1].long())), TypeError, r"^knn masked\b"),
    ("knn_masked_shape", lambda s: dict(knn=(good_knn(s)[0], good_knn(s)[1][..., :2])), ValueError,
     r"^knn masked\b"),
    ("knn_k_mismatch", lambda s: dict(k=5, knn=good_knn(s)), ValueError, r"^k\b"),
    ("knn_bad_k", lambda s: dict(k=0, knn=good_knn(s)), ValueError, r"^k\b"),
    ("knn_meta", lambda s: dict(knn=tuple(t.to(META) for t in good_knn(s))), ValueError, r"\bknn"),
]


@pytest.mark.parametrize("make, exc, pattern", [c[1:] for c in FORWARD_CASES], ids=[c[0] for c in FORWARD_CASES])
def test_forward_rejects(scene, module, make, exc, pattern):
    kwargs = base_kwargs(scene)
    kwargs.update(make(scene))
    args = [kwargs.pop(n) for n in ("q", "kv", "q_pose", "kv_pose", "k")]
    with pytest.raises(exc, match=pattern):
        module(*args, **kwargs)


FUNCTIONAL_CASES = [
    ("in_proj_weight_shape", lambda p: dict(in_proj_weight=p["in_proj_weight"][: 2 * D]), ValueError,
     r"^in_proj_weight\b"),
    ("in_proj_bias_shape", lambda p: dict(in_proj_bias=p["in_proj_bias"][:D]), ValueError, r"^in_proj_bias\b"),
    ("out_proj_weight_shape", lambda p: dict(out_proj_weight=p["out_proj_weight"][:, :8]), ValueError,
     r"^out_proj_weight\b"),
    ("out_proj_bias_shape", lambda p: dict(out_proj_bias=p["out_proj_bias"][:8]), ValueError, r"^out_proj_bias\b"),
    ("rpe_weight_rows", lambda p: dict(rpe_weight=p["rpe_weight"][:D]), ValueError, r"rpe[._]weight"),
    ("rpe_weight_d_rpe", lambda p: dict(rpe_weight=p["rpe_weight"][:, :12]), ValueError, r"^d_rpe\b"),
    ("rpe_bias_shape", lambda p: dict(rpe_bias=p["rpe_bias"][:D]), ValueError, r"rpe[._]bias"),
    ("n_head_not_divisor", lambda p: dict(n_head=3), ValueError, r"\bn_head\b"),
    ("n_head_zero", lambda p: dict(n_head=0), ValueError, r"\bn_head\b"),
    ("dropout_negative", lambda p: dict(dropout_p=-0.1), ValueError, r"^dropout\b"),
    ("dropout_one", lambda p: dict(dropout_p=1.0), ValueError, r"^dropout\b"),
    ("backend_name", lambda p: dict(backend="cuda"), ValueError, r"^backend\b"),
    ("backend_none", lambda p: dict(backend=None), ValueError, r"^backend\b"),
]


@pytest.mark.parametrize("make, exc, pattern", [c[1:] for c in FUNCTIONAL_CASES],
                         ids=[c[0] for c in FUNCTIONAL_CASES])
def test_functional_rejects(scene, make, exc, pattern):
    weights = functional_weights(make_params(scene["seed"], D, dtype=torch.float32))
    kwargs = dict(weights, n_head=H)
    kwargs.update(make(kwargs))
    with pytest.raises(exc, match=pattern):
        kk.knarpe_attention(scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], 3, **kwargs)


CONSTRUCTOR_CASES = [
    ("D_not_divisible", dict(d_model=16, n_head=3), ValueError, r"\bn_head\b"),
    ("n_head_zero", dict(d_model=16, n_head=0), ValueError, r"^n_head\b"),
    ("n_head_float", dict(d_model=16, n_head=2.0), ValueError, r"^n_head\b"),
    ("d_model_negative", dict(d_model=-16, n_head=2), ValueError, r"^d_model\b"),
    ("d_model_bool", dict(d_model=True, n_head=1), ValueError, r"^d_model\b"),
    ("d_rpe_12", dict(d_model=16, n_head=2, d_rpe=12), ValueError, r"^d_rpe\b"),
    ("d_rpe_4", dict(d_model=16, n_head=2, d_rpe=4), ValueError, r"^d_rpe\b"),
    ("d_rpe_0", dict(d_model=16, n_head=2, d_rpe=0), ValueError, r"^d_rpe\b"),
    ("d_rpe_negative", dict(d_model=16, n_head=2, d_rpe=-8), ValueError, r"^d_rpe\b"),
    ("d_rpe_float", dict(d_model=16, n_head=2, d_rpe=16.0), ValueError, r"^d_rpe\b"),
    ("d_model_not_multiple_of_8", dict(d_model=12, n_head=2), ValueError, r"^d_rpe\b"),
    ("dropout_negative", dict(d_model=16, n_head=2, dropout=-0.5), ValueError, r"^dropout\b"),
    ("dropout_one", dict(d_model=16, n_head=2, dropout=1.0), ValueError, r"^dropout\b"),
    ("backend_name", dict(d_model=16, n_head=2, backend="cuda"), ValueError, r"^backend\b"),
    ("backend_case", dict(d_model=16, n_head=2, backend="Reference"), ValueError, r"^backend\b"),
]


@pytest.mark.parametrize("kwargs, exc, pattern", [c[1:] for c in CONSTRUCTOR_CASES],
                         ids=[c[0] for c in CONSTRUCTOR_CASES])
def test_constructor_rejects(kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        kk.KnarpeAttention(**kwargs)


KNN_CASES = [
    ("k_zero", dict(k=0), ValueError, r"^k\b"),
    ("k_float", dict(k=2.5), TypeError, r"^k\b"),
    ("k_none", dict(k=None), TypeError, r"^k\b"),
    ("q_pose_shape", dict(q_pose=torch.randn(B, M, 2)), ValueError, r"^q_pose\b"),
    ("q_pose_int", dict(q_pose=torch.zeros(B, M, 3, dtype=torch.int64)), TypeError, r"^q_pose\b"),
    ("kv_pose_batch", dict(kv_pose=torch.randn(B + 1, N, 3)), ValueError, r"^kv_pose\b"),
    ("kv_invalid_dtype", dict(kv_invalid=torch.zeros(B, N, dtype=torch.int32)), TypeError, r"^kv_invalid\b"),
    ("kv_invalid_shape", dict(kv_invalid=torch.zeros(B, M, dtype=torch.bool)), ValueError, r"^kv_invalid\b"),
    ("dist_limit_shape", dict(dist_limit=torch.ones(M, B)), ValueError, r"^dist_limit\b"),
    ("dist_limit_dtype", dict(dist_limit=torch.ones(B, M, dtype=torch.int32)), TypeError, r"^dist_limit\b"),
    ("kv_pose_meta", dict(kv_pose=torch.randn(B, N, 3, device=META)), ValueError, r"\bkv_pose\b"),
    ("backend", dict(backend="gpu"), ValueError, r"^backend\b"),
]


@pytest.mark.parametrize("override, exc, pattern", [c[1:] for c in KNN_CASES], ids=[c[0] for c in KNN_CASES])
def test_knn_select_rejects(scene, override, exc, pattern):
    kwargs = dict(q_pose=scene["q_pose"], kv_pose=scene["kv_pose"], k=3)
    kwargs.update(override)
    with pytest.raises(exc, match=pattern):
        kk.knn_select(kwargs.pop("q_pose"), kwargs.pop("kv_pose"), kwargs.pop("k"), **kwargs)


def test_encoding_functions_reject():
    rel = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=r"^d_rpe\b"):
        kk.pose_encoding(rel, 12)
    with pytest.raises(ValueError, match=r"^d_rpe\b"):
        kk.pose_encoding(rel, True)
    with pytest.raises(ValueError, match=r"^rel_pose\b"):
        kk.pose_encoding(torch.zeros(2, 2), 8)
    with pytest.raises(ValueError, match=r"^rel_pose\b"):
        kk.pose_encoding([0.0, 0.0, 0.0], 8)
    with pytest.raises(TypeError, match=r"^rel_pose\b"):
        kk.pose_encoding(torch.zeros(2, 3, dtype=torch.int64), 8)
    with pytest.raises(ValueError, match=r"^d_rpe\b"):
        encoding.check_d_rpe(20)
    qp, kp = torch.zeros(B, M, 3), torch.zeros(B, N, 3)
    idx = torch.zeros(B, M, 2, dtype=torch.int64)
    with pytest.raises(TypeError, match=r"^idx\b"):
        kk.relative_pose(qp, kp, idx.float())
    with pytest.raises(ValueError, match=r"^idx\b"):
        kk.relative_pose(qp, kp, idx[:, :1])
    with pytest.raises(ValueError, match=r"^q_pose\b"):
        kk.relative_pose(qp[..., :2], kp, idx)
    with pytest.raises(ValueError, match=r"^kv_pose\b"):
        kk.relative_pose(qp, kp[:1], idx)


def test_valid_edge_arguments_are_accepted(scene, module):
    """The checks are not over-eager: 0-d dist_limit tensors, int dist_limit, int32 knn, G = 1 as 4-D."""
    kw = base_kwargs(scene)
    args = [kw.pop(n) for n in ("q", "kv", "q_pose", "kv_pose", "k")]
    with torch.no_grad():
        a = module(*args, dist_limit=torch.tensor(7.0))
        b = module(*args, dist_limit=torch.full((B, M), 7.0))
        c = module(*args, dist_limit=7)
        assert torch.equal(a, b) and torch.equal(a, c), f"seed {scene['seed']}"
        idx, masked = good_knn(scene)
        module(*args[:4], knn=(idx.int(), masked))
        four_d = module(args[0][:, :, None], *args[1:])
        assert torch.equal(four_d[:, :, 0], module(*args))
