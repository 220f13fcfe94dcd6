"""KnarpeAttention (reference backend) properties: invariances, masking, anchors, selection
reuse, empty inputs, non-finite poses, gradients, dropout, and the published state dict."""

from __future__ import annotations

import math
import re

import pytest
import torch

import knarpe_kernels as kk
from helpers import (fresh_seed, functional_weights, generator, load_params, make_params, make_scene,
                     oracle_attention, oracle_encoding, oracle_rel_pose, poison, reference_file, rel_err)

STATE_DICT_LISTING = "hptr_published_state_dict.txt"  # helpers.reference_file finds it


def module_for(params, D, H, d_rpe=None, bias=True, dtype=torch.float64, dropout=0.0):
    m = kk.KnarpeAttention(D, H, d_rpe=d_rpe, bias=bias, dropout=dropout, backend="reference").to(dtype)
    return load_params(m, params)


def call(module, sc, k, **kw):
    kw.setdefault("kv_invalid", sc.get("kv_invalid"))
    kw.setdefault("q_invalid", sc.get("q_invalid"))
    return module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], k, **kw)


def setup(seed, D=16, H=2, d_rpe=None, bias=True, **scene_kw):
    sc = make_scene(seed, D=D, **scene_kw)
    params = make_params(seed, D, d_rpe, bias=bias)
    return sc, module_for(params, D, H, d_rpe, bias), params


# --------------------------------------------------------------------------------------------
# invariances
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rep", range(3), ids=lambda r: f"r{r}")
def test_rigid_motion_invariance(rep):
    seed = fresh_seed()
    gen = generator(seed + 7)
    sc, module, _ = setup(seed, B=2, M=5, N=8, G=3, kv_invalid_frac=0.2, q_invalid_frac=0.2)
    lim = 4.0 + 10 * torch.rand(2, 5, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        out, knn = call(module, sc, 5, dist_limit=lim, return_knn=True)
    phi = float(torch.rand(1, generator=gen)) * 2 * math.pi - math.pi
    t = (torch.rand(2, generator=gen, dtype=torch.float64) * 2 - 1) * 50
    c, s = math.cos(phi), math.sin(phi)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)

    def move(pose):
        xy = pose[..., :2] @ R.T + t
        return torch.cat([xy, pose[..., 2:] + phi], dim=-1)

    moved = dict(sc, q_pose=move(sc["q_pose"]), kv_pose=move(sc["kv_pose"]))
    with torch.no_grad():
        out2, knn2 = call(module, moved, 5, dist_limit=lim, return_knn=True)
    msg = f"seed {seed}, phi {phi:.4f}"
    assert torch.equal(knn[1], knn2[1]), msg
    assert torch.equal(knn[0][~knn[1]], knn2[0][~knn2[1]]), msg
    assert rel_err(out2, out) <= 1e-10, f"rel err {rel_err(out2, out):.3e}; {msg}"


@pytest.mark.parametrize("rep", range(3), ids=lambda r: f"r{r}")
def test_key_permutation_invariance(rep):
    seed = fresh_seed()
    gen = generator(seed + 3)
    sc, module, _ = setup(seed, B=2, M=4, N=9, G=2, kv_invalid_frac=0.3)
    perm = torch.randperm(9, generator=gen)
    permuted = dict(sc, kv=sc["kv"][:, perm], kv_pose=sc["kv_pose"][:, perm], kv_invalid=sc["kv_invalid"][:, perm])
    with torch.no_grad():
        out, (idx, masked) = call(module, sc, 4, dist_limit=12.0, return_knn=True)
        out2, (idx2, masked2) = call(module, permuted, 4, dist_limit=12.0, return_knn=True)
    msg = f"seed {seed}, perm {perm.tolist()}"
    assert rel_err(out2, out) <= 1e-12, msg
    assert torch.equal(masked, masked2), msg
    assert torch.equal(perm[idx2][~masked2], idx[~masked]), msg


def _add_padding(sc, seed, n_pad, feature_value, pose_value):
    """Insert n_pad invalid keys at random places (index 0 always among them)."""
    gen = generator(seed + 11)
    B, N, D = sc["kv"].shape
    total = N + n_pad
    order = torch.randperm(total - 1, generator=gen) + 1
    pad_pos = torch.cat([torch.tensor([0]), order[: n_pad - 1]]).sort().values
    is_pad = torch.zeros(total, dtype=torch.bool)
    is_pad[pad_pos] = True
    real_pos = (~is_pad).nonzero().flatten()
    kv = torch.empty(B, total, D, dtype=sc["kv"].dtype)
    kv_pose = torch.empty(B, total, 3, dtype=sc["kv_pose"].dtype)
    kv[:, real_pos], kv_pose[:, real_pos] = sc["kv"], sc["kv_pose"]
    # arbitrary garbage, and poses right on top of query 0 (they would be its nearest keys)
    kv[:, pad_pos] = torch.randn(B, n_pad, D, generator=gen, dtype=kv.dtype) * 1e3
    kv_pose[:, pad_pos] = sc["q_pose"][:, :1].expand(B, n_pad, 3)
    inv = is_pad[None].expand(B, total).clone()
    base_inv = sc["kv_invalid"] if sc["kv_invalid"] is not None else torch.zeros(B, N, dtype=torch.bool)
    inv[:, real_pos] = base_inv
    pad_mask = is_pad[None].expand(B, total)
    if feature_value is not None:
        kv = poison(kv, pad_mask, feature_value)
    if pose_value is not None:
        kv_pose = poison(kv_pose, pad_mask, pose_value)
    return dict(sc, kv=kv, kv_pose=kv_pose, kv_invalid=inv), is_pad, real_pos


# kv_inv: the fraction of the real keys that are invalid too
PAD_CASES = {"k_lt_valid": dict(k=3, kv_inv=0.0), "k_gt_valid": dict(k=9, kv_inv=0.2),
             "dist_limit": dict(k=4, dist_limit=9.0, kv_inv=0.2)}


def _check_padding(feature_value, pose_value, name):
    kw = dict(PAD_CASES[name])
    k, kv_inv = kw.pop("k"), kw.pop("kv_inv")
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=4, N=6, G=2, kv_invalid_frac=kv_inv)
    padded, is_pad, real_pos = _add_padding(sc, seed, 4, feature_value, pose_value)
    with torch.no_grad():
        out = call(module, sc, k, **kw)
        out_pad, (idx, masked) = call(module, padded, k, return_knn=True, **kw)
    msg = f"case {name}, seed {seed}, padding at {is_pad.nonzero().flatten().tolist()}"
    assert not is_pad[idx[~masked]].any(), f"a padding key was selected; {msg}"
    chosen_invalid = torch.gather(padded["kv_invalid"], 1, idx.flatten(1)).view_as(idx)
    assert not chosen_invalid[~masked].any(), f"an invalid key was selected; {msg}"
    e = rel_err(out_pad, out)
    assert e <= 1e-12, f"padding changed the output: rel err {e}; {msg}"


@pytest.mark.parametrize("name", list(PAD_CASES))
def test_padded_keys_with_garbage_are_ignored(name):
    """Invalid keys with arbitrary finite features and poses at the queries change nothing."""
    _check_padding(None, None, name)


@pytest.mark.parametrize("pose_value", [math.nan, math.inf], ids=["nan_pose", "inf_pose"])
@pytest.mark.parametrize("name", list(PAD_CASES))
def test_padded_keys_with_nan_features_are_ignored(name, pose_value):
    """Padding rows are often uninitialised memory: NaN features/poses must not leak (NaN * 0 = NaN)."""
    _check_padding(math.nan, pose_value, name)


@pytest.mark.parametrize("pose_value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_padded_keys_with_nonfinite_poses_only(pose_value):
    _check_padding(None, pose_value, "k_gt_valid")


def test_invalid_queries_with_nan_features_and_poses():
    """Padded queries may hold garbage: their output is exactly 0 and the others are unchanged."""
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=5, N=6, G=2)
    qi = torch.zeros(2, 5, dtype=torch.bool)
    qi[0, 1] = qi[1, 0] = qi[1, 4] = True
    with torch.no_grad():
        clean = call(module, sc, 3, q_invalid=qi)
        dirty = call(module, dict(sc, q=poison(sc["q"], qi), q_pose=poison(sc["q_pose"], qi)), 3, q_invalid=qi)
    msg = f"seed {seed}"
    assert torch.equal(dirty[qi], torch.zeros_like(dirty[qi])), msg
    assert torch.equal(dirty, clean), msg


# --------------------------------------------------------------------------------------------
# exact zeros
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [None, 3], ids=["G1", "G3"])
@pytest.mark.parametrize("how", ["tiny_dist_limit", "negative_dist_limit", "tiny_tensor_limit", "all_keys_invalid",
                                 "q_invalid"])
def test_queries_without_neighbours_are_exactly_zero(how, G):
    seed = fresh_seed()
    B, M, N = 2, 4, 5
    sc, module, _ = setup(seed, B=B, M=M, N=N, G=G)
    kw = {}
    zero_rows = torch.ones(B, M, dtype=torch.bool)
    if how == "tiny_dist_limit":
        kw["dist_limit"] = 1e-6
    elif how == "negative_dist_limit":
        kw["dist_limit"] = -1.0
    elif how == "tiny_tensor_limit":
        lim = torch.full((B, M), 1e3, dtype=torch.float64)
        lim[0, 1] = lim[1, 3] = 1e-9
        kw["dist_limit"] = lim
        zero_rows = lim < 1
    elif how == "all_keys_invalid":
        inv = torch.zeros(B, N, dtype=torch.bool)
        inv[1] = True
        kw["kv_invalid"] = inv
        zero_rows = torch.tensor([[False] * M, [True] * M])
    else:
        qi = torch.zeros(B, M, dtype=torch.bool)
        qi[0, 0] = qi[1, 2] = True
        kw["q_invalid"] = qi
        zero_rows = qi
    with torch.no_grad():
        out = call(module, sc, 3, **kw)
    msg = f"{how}, seed {seed}"
    assert torch.equal(out[zero_rows], torch.zeros_like(out[zero_rows])), msg
    nonzero = out[~zero_rows].reshape(-1, 16)
    assert (nonzero != 0).any(-1).all(), msg  # the rest are real outputs (biases are non-zero)


# --------------------------------------------------------------------------------------------
# anchors, k > N, one neighbour, reuse
# --------------------------------------------------------------------------------------------
def test_G_anchors_equal_separate_calls():
    seed = fresh_seed()
    G = 4
    sc, module, _ = setup(seed, B=2, M=5, N=7, G=G, kv_invalid_frac=0.3, q_invalid_frac=0.2)
    with torch.no_grad():
        out = call(module, sc, 4, dist_limit=11.0)
        for g in range(G):
            single = call(module, dict(sc, q=sc["q"][:, :, g]), 4, dist_limit=11.0)
            assert rel_err(out[:, :, g], single) <= 1e-13, f"anchor {g}, seed {seed}"


@pytest.mark.parametrize("k", [5, 6, 11])
def test_k_larger_than_N_gives_N_real_slots(k):
    seed = fresh_seed()
    N = 5
    sc, module, _ = setup(seed, B=2, M=3, N=N, G=2)
    idx, masked = kk.knn_select(sc["q_pose"], sc["kv_pose"], k)
    assert idx.shape == (2, 3, k) and masked.shape == (2, 3, k)
    assert not masked[..., :N].any() and masked[..., N:].all(), f"seed {seed}"
    assert torch.equal(idx[..., :N].sort(-1).values, torch.arange(N).expand(2, 3, N)), f"seed {seed}"
    assert ((idx >= 0) & (idx < N)).all()
    with torch.no_grad():
        assert rel_err(call(module, sc, k), call(module, sc, N)) <= 1e-13, f"seed {seed}"


@pytest.mark.parametrize("G", [None, 2], ids=["G1", "G2"])
def test_one_neighbour_by_hand(G):
    """With k = 1 the softmax is 1: out = W^o (v_j + rpe_v) + b^o for the nearest key j."""
    seed = fresh_seed()
    D, d_rpe = 16, 8
    sc, module, p = setup(seed, D=D, d_rpe=d_rpe, B=2, M=3, N=6, G=G)
    with torch.no_grad():
        out = call(module, sc, 1)
    W_v, b_v = p["in_proj_weight"][2 * D:], p["in_proj_bias"][2 * D:]
    W_rv, b_rv = p["mlp_rpe.weight"][D:], p["mlp_rpe.bias"][D:]
    for b in range(2):
        for m in range(3):
            d = (sc["kv_pose"][b, :, :2] - sc["q_pose"][b, m, :2]).norm(dim=-1)
            j = int(d.argmin())
            rho = torch.tensor(oracle_encoding(oracle_rel_pose(sc["q_pose"][b, m].tolist(),
                                                               sc["kv_pose"][b, j].tolist()), d_rpe),
                               dtype=torch.float64)
            v = W_v @ sc["kv"][b, j] + b_v
            rv = W_rv @ rho + b_rv
            expected = p["out_proj_weight"] @ (v + rv) + p["out_proj_bias"]
            expected = expected if G is None else expected.expand(G, D)  # no q dependence with one key
            assert rel_err(out[b, m], expected) <= 1e-12, f"query {b},{m}, seed {seed}"


def test_knn_reuse_equals_fresh_selection():
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=5, N=8, G=3, kv_invalid_frac=0.25, q_invalid_frac=0.2)
    lim = 10.0
    with torch.no_grad():
        fresh, knn = call(module, sc, 4, dist_limit=lim, return_knn=True)
        selected = kk.knn_select(sc["q_pose"], sc["kv_pose"], 4, kv_invalid=sc["kv_invalid"], dist_limit=lim)
        msg = f"seed {seed}"
        assert torch.equal(knn[0], selected[0]) and torch.equal(knn[1], selected[1]), msg
        assert knn[0].dtype == torch.int64 and knn[1].dtype == torch.bool
        # reuse: same masks again, masks left out, k left out, int32 indices
        assert torch.equal(call(module, sc, 4, dist_limit=lim, knn=knn), fresh), msg
        assert torch.equal(call(module, sc, None, knn=knn), fresh), msg
        assert torch.equal(call(module, sc, None, knn=(knn[0].int(), knn[1])), fresh), msg
        # a selection without the limit, restricted by the limit at reuse time
        unlimited = kk.knn_select(sc["q_pose"], sc["kv_pose"], 4, kv_invalid=sc["kv_invalid"])
        reused, knn2 = call(module, sc, 4, dist_limit=lim, knn=unlimited, return_knn=True)
        assert torch.equal(reused, fresh), msg
        assert torch.equal(knn2[1], knn[1]), msg
        # and a selection without kv_invalid, restricted at reuse time (masks only, never adds)
        no_inv = kk.knn_select(sc["q_pose"], sc["kv_pose"], 4)
        _, knn3 = call(module, sc, 4, knn=no_inv, return_knn=True)
        assert torch.equal(knn3[1], no_inv[1] | torch.gather(sc["kv_invalid"], 1, no_inv[0].flatten(1)).view_as(no_inv[1]))


def test_reused_out_of_range_indices_never_read_outside_kv():
    """Reused indices are not range-checked (no device sync); backends must read clamped ones."""
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=3, N=5)
    idx, masked = kk.knn_select(sc["q_pose"], sc["kv_pose"], 3)
    wild = idx.clone()
    wild[0, 0, 0], wild[1, 2, 1], wild[0, 1, 2] = 5, -1, 10 ** 9
    with torch.no_grad():
        out = call(module, sc, None, knn=(wild, masked))
        clamped = call(module, sc, None, knn=(wild.clamp(0, 4), masked))
    assert torch.equal(out, clamped), f"seed {seed}"


def test_non_contiguous_inputs():
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=4, N=6, G=3, kv_invalid_frac=0.2)
    nc = dict(sc,
              q=sc["q"].transpose(0, 2).contiguous().transpose(0, 2),  # same values, permuted strides
              kv=torch.stack([sc["kv"], sc["kv"]], -1)[..., 0],  # every other element
              kv_pose=sc["kv_pose"].transpose(0, 1).contiguous().transpose(0, 1),
              q_pose=torch.cat([sc["q_pose"], sc["q_pose"]], -1)[..., :3])
    assert not (nc["q"].is_contiguous() or nc["kv"].is_contiguous() or nc["q_pose"].is_contiguous())
    with torch.no_grad():
        assert rel_err(call(module, nc, 4), call(module, sc, 4)) <= 1e-14, f"seed {seed}"


def test_return_knn_matches_knn_select():
    seed = fresh_seed()
    gen = generator(seed)
    sc, module, _ = setup(seed, B=3, M=4, N=10, kv_invalid_frac=0.3)
    lim = 3 + 10 * torch.rand(3, 4, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        out, (idx, masked) = call(module, sc, 6, dist_limit=lim, return_knn=True)
    ref_idx, ref_masked = kk.knn_select(sc["q_pose"], sc["kv_pose"], 6, kv_invalid=sc["kv_invalid"], dist_limit=lim)
    assert torch.equal(idx, ref_idx) and torch.equal(masked, ref_masked), f"seed {seed}"
    assert torch.equal(out, call(module, sc, 6, dist_limit=lim)), f"seed {seed}"


# --------------------------------------------------------------------------------------------
# empty inputs
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [None, 3], ids=["G1", "G3"])
@pytest.mark.parametrize("B, M, N", [(2, 0, 5), (2, 3, 0), (2, 0, 0), (0, 3, 4)], ids=["M0", "N0", "M0N0", "B0"])
def test_empty_inputs(B, M, N, G):
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=B, M=M, N=N, G=G)
    out, (idx, masked) = call(module, sc, 3, return_knn=True)
    assert out.shape == sc["q"].shape and out.dtype == torch.float64
    assert torch.equal(out, torch.zeros_like(out))
    assert idx.shape == (B, M, 3) and masked.shape == (B, M, 3) and masked.all()
    out.sum().backward()  # the graph is intact


def test_empty_kv_gives_zero_gradients_to_every_parameter():
    """N = 0 (e.g. a scene without traffic lights): every parameter must still get a gradient
    (zeros, not None), or DistributedDataParallel and optimisers see unused parameters."""
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=3, N=0)
    call(module, sc, 3).sum().backward()
    for name, p in module.named_parameters():
        assert p.grad is not None, f"{name} got no gradient with N = 0"
        assert torch.equal(p.grad, torch.zeros_like(p.grad)), name


# --------------------------------------------------------------------------------------------
# non-finite poses
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("pose_dtype", [torch.float64, torch.float32], ids=["fp64", "fp32"])
@pytest.mark.parametrize("rep", range(2), ids=lambda r: f"r{r}")
def test_nonfinite_poses(pose_dtype, rep):
    seed = fresh_seed()
    gen = generator(seed + 5)
    B, M, N, k = 2, 6, 9, 4
    dtype = torch.float64 if pose_dtype == torch.float64 else torch.float32
    sc = make_scene(seed, B=B, M=M, N=N, G=2, dtype=dtype, pose_dtype=pose_dtype)
    module = module_for(make_params(seed, 16, dtype=dtype), 16, 2, dtype=dtype)
    bad_values = [math.nan, math.inf, -math.inf, 1e30 if pose_dtype == torch.float32 else 1e200]
    for pose in (sc["q_pose"], sc["kv_pose"]):
        n = pose.shape[1]
        for b in range(B):
            for t in torch.randperm(n, generator=gen)[: n // 3].tolist():
                c = int(torch.randint(0, 3, (1,), generator=gen))  # x, y or both
                v = bad_values[int(torch.randint(0, len(bad_values), (1,), generator=gen))]
                if c == 2:
                    pose[b, t, :] = v
                else:
                    pose[b, t, c] = v
    msg = f"seed {seed}, q_pose {sc['q_pose'].tolist()}, kv_pose {sc['kv_pose'].tolist()}"
    idx, masked = kk.knn_select(sc["q_pose"], sc["kv_pose"], k)
    assert ((idx >= 0) & (idx < N)).all(), msg
    key_ok = torch.isfinite(sc["kv_pose"]).all(-1)
    q_ok = torch.isfinite(sc["q_pose"]).all(-1)
    for b in range(B):
        for m in range(M):
            for s in range(k):
                if not masked[b, m, s]:
                    assert key_ok[b, idx[b, m, s]], f"non-finite key selected at {b},{m},{s}; {msg}"
                    assert q_ok[b, m], f"query {b},{m} with a non-finite pose got a neighbour; {msg}"
    with torch.no_grad():
        out = call(module, sc, k)
    assert torch.isfinite(out).all(), msg
    no_nbr = masked.all(-1)
    assert torch.equal(out[no_nbr], torch.zeros_like(out[no_nbr])), msg


# --------------------------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [None, 2], ids=["G1", "G2"])
def test_gradcheck(G):
    seed = fresh_seed()
    D, H = 8, 2
    sc = make_scene(seed, B=1, M=3, N=5, D=D, G=G, kv_invalid_frac=0.2)
    p = make_params(seed, D, 8)
    w = functional_weights(p)
    names = list(w)
    inputs = [sc["q"].clone().requires_grad_(), sc["kv"].clone().requires_grad_()]
    inputs += [w[n].clone().requires_grad_() for n in names]
    qinv = torch.tensor([[False, True, False]])

    def f(q, kv, *weights):
        return kk.knarpe_attention(q, kv, sc["q_pose"], sc["kv_pose"], 3, **dict(zip(names, weights)), n_head=H,
                                   kv_invalid=sc["kv_invalid"], q_invalid=qinv, dist_limit=12.0,
                                   backend="reference")

    assert torch.autograd.gradcheck(f, tuple(inputs), eps=1e-6, atol=1e-7, rtol=1e-5, fast_mode=True), f"seed {seed}"

    def features_only(q, kv):  # the full (slow-mode) Jacobian for the features, which are few
        return f(q, kv, *inputs[2:])

    assert torch.autograd.gradcheck(features_only, (inputs[0], inputs[1]), eps=1e-6, atol=1e-7, rtol=1e-5), \
        f"seed {seed}"


def test_gradients_reach_features_and_parameters_not_poses():
    seed = fresh_seed()
    sc, module, _ = setup(seed, B=2, M=4, N=6, G=3, kv_invalid_frac=0.2)
    q = sc["q"].clone().requires_grad_()
    kv = sc["kv"].clone().requires_grad_()
    q_pose = sc["q_pose"].clone().requires_grad_()
    kv_pose = sc["kv_pose"].clone().requires_grad_()
    out = module(q, kv, q_pose, kv_pose, 4, kv_invalid=sc["kv_invalid"])
    (out * torch.randn_like(out)).sum().backward()
    assert q.grad is not None and q.grad.abs().sum() > 0, f"seed {seed}"
    assert kv.grad is not None and kv.grad.abs().sum() > 0, f"seed {seed}"
    for name, prm in module.named_parameters():
        assert prm.grad is not None and torch.isfinite(prm.grad).all(), name
        if name != "mlp_rpe.bias":
            assert prm.grad.abs().sum() > 0, name
    # the key half of the RPE bias is constant over a query's neighbours: it cancels in the softmax
    D = 16
    assert module.mlp_rpe.bias.grad[:D].abs().max() <= 1e-12 * (1 + module.mlp_rpe.bias.grad[D:].abs().max())
    assert module.mlp_rpe.bias.grad[D:].abs().sum() > 0
    assert q_pose.grad is None and kv_pose.grad is None


def test_no_grad_and_inference_mode():
    seed = fresh_seed()
    sc, module, _ = setup(seed)
    with torch.no_grad():
        a = call(module, sc, 3)
    with torch.inference_mode():
        b = call(module, sc, 3)
    assert not a.requires_grad and torch.equal(a, b)


# --------------------------------------------------------------------------------------------
# dropout, dtypes, autocast
# --------------------------------------------------------------------------------------------
def test_dropout_only_in_training():
    seed = fresh_seed()
    sc = make_scene(seed, B=2, M=6, N=8)
    p = make_params(seed, 16)
    plain = module_for(p, 16, 2)
    drop = module_for(p, 16, 2, dropout=0.5)
    drop.eval()
    with torch.no_grad():
        assert torch.equal(call(drop, sc, 5), call(plain, sc, 5))
        drop.train()
        torch.manual_seed(seed)
        trained = call(drop, sc, 5)
    assert not torch.allclose(trained, call(plain, sc, 5)), f"seed {seed}"
    assert torch.isfinite(trained).all()


def test_cpu_autocast_bf16():
    seed = fresh_seed()
    sc = make_scene(seed, B=2, M=5, N=7, D=32, dtype=torch.float32, pose_dtype=torch.float32)
    p = make_params(seed, 32, dtype=torch.float32)
    module = module_for(p, 32, 4, dtype=torch.float32)
    with torch.no_grad():
        full = call(module, sc, 4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = call(module, sc, 4)
            low_q = call(module, dict(sc, q=sc["q"].bfloat16(), kv=sc["kv"].bfloat16()), 4)
    assert low.dtype == torch.bfloat16 and low_q.dtype == torch.bfloat16
    assert rel_err(low, full) <= 2e-2, f"seed {seed}"
    assert rel_err(low_q, full) <= 2e-2, f"seed {seed}"


def test_module_defaults_and_bias_false():
    m = kk.KnarpeAttention(32, 4)
    assert (m.d_model, m.n_head, m.d_head, m.d_rpe) == (32, 4, 8, 32)
    assert m.mlp_rpe.weight.shape == (64, 32)
    nb = kk.KnarpeAttention(32, 4, d_rpe=16, bias=False)
    assert nb.in_proj_bias is None and nb.out_proj_bias is None and nb.mlp_rpe.bias is None
    assert set(nb.state_dict()) == {"in_proj_weight", "out_proj_weight", "mlp_rpe.weight"}
    assert "d_rpe=16" in repr(nb) and "bias=False" in repr(nb)


# --------------------------------------------------------------------------------------------
# published state dict
# --------------------------------------------------------------------------------------------
def _published_attn_group():
    """name -> shape of the first '...attn.*' group of one layer, prefix stripped."""
    groups = {}
    for line in reference_file(STATE_DICT_LISTING).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, shape = line.split()
        mm = re.match(r"^(.*\.attn)\.(.+)$", name)
        if mm:
            groups.setdefault(mm.group(1), {})[mm.group(2)] = tuple(int(s) for s in shape.split("x"))
    assert groups, "no ...attn.* parameters in the published listing"
    return next(iter(groups.values())), len(groups)


def test_published_state_dict_loads_and_is_used():
    shapes, n_groups = _published_attn_group()
    assert shapes == {"in_proj_weight": (768, 256), "in_proj_bias": (768,), "out_proj_weight": (256, 256),
                      "out_proj_bias": (256,), "mlp_rpe.weight": (512, 256), "mlp_rpe.bias": (512,)}
    assert n_groups >= 6
    seed = fresh_seed()
    gen = generator(seed)
    state = {n: torch.randn(*s, generator=gen) / math.sqrt(s[-1] if len(s) == 2 else 4) for n, s in shapes.items()}
    module = kk.KnarpeAttention(256, 4)
    assert set(module.state_dict()) == set(state)
    module.load_state_dict(state, strict=True)
    for n, t in module.state_dict().items():
        assert torch.equal(t, state[n]), n
    # the module computes with exactly those tensors: against the oracle fed the published ones
    sc = make_scene(seed, B=1, M=2, N=4, D=256, dtype=torch.float32, pose_dtype=torch.float32)
    with torch.no_grad():
        out = module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 3)
    expected = oracle_attention(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 3, state, 4)
    assert rel_err(out, expected) <= 1e-5, f"rel err {rel_err(out, expected):.3e}, seed {seed}"
    # and a round trip gives the same names and tensors back
    again = kk.KnarpeAttention(256, 4)
    again.load_state_dict(module.state_dict(), strict=True)
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), module.state_dict().values()))
