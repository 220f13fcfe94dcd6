"""The fused Triton backward (knarpe_kernels/triton/attention_bwd.py), through the interpreter.

* gradcheck (float64, fast mode) of the whole module function w.r.t. q, kv and every weight,
  and of the attention core with dropout at a fixed seed, atomic and deterministic scatters;
* gradients of every input and parameter against the reference backend's autograd in float64
  on the same (dtype-rounded) inputs and weights: masked slots, queries with no neighbour,
  invalid queries, invalid keys, keys chosen by no query (exactly zero) and by many; G = 1 and 6;
  the fused-KNN path and the knn= path; fp32 and bf16;
* dropout: the keep rate, and the core's gradients against a torch computation that rebuilds
  the kernel's dropout mask from the same Philox offsets;
* the deterministic scatter against the atomic one (bitwise run-to-run only on CUDA);
* NaN features of masked / invalid tokens never leak; double backward raises;
* a training call's backward takes each packed weight apart once (no slice per block); eager
  training calls bypass the registered ops with the same gradients.

Every buffer the kernels must fully write starts as NaN (POISON_OUTPUTS). Seeds are fresh per
run and printed in failure messages (KNARPE_TEST_SEED replays one).
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

triton = pytest.importorskip("triton")
import triton.language as tl  # noqa: E402

import knarpe_kernels as kk  # noqa: E402
from knarpe_kernels.encoding import gather_tokens, pose_encoding, relative_pose  # noqa: E402
from knarpe_kernels.triton import attention_bwd, attention_fwd  # noqa: E402
from knarpe_kernels.triton.attention_fwd import internal_rpe_order, project_inputs  # noqa: E402

from helpers import fresh_seed, generator, load_params, make_params, make_scene, rel_err  # noqa: E402

TOL = {torch.float32: 1e-4, torch.bfloat16: 2e-2, torch.float16: 1e-2}
DTYPE_ID = {torch.float64: "fp64", torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}
ON_CPU_INTERPRETER = os.environ.get("TRITON_INTERPRET") == "1"
if not ON_CPU_INTERPRETER and not torch.cuda.is_available():
    pytest.skip("needs TRITON_INTERPRET=1 (CPU) or a CUDA device", allow_module_level=True)
DEVICE = "cpu" if ON_CPU_INTERPRETER else "cuda"
# float64 kernels run only through the interpreter: Triton 3.6 cannot compile their fp64 dots for
# sm_90, so the dispatcher refuses float64 on CUDA (test_float64_on_cuda_is_refused_with_the_reason)
fp64_kernels = pytest.mark.skipif(not ON_CPU_INTERPRETER, reason="float64 kernels: interpreter only (CPU, CI)")


@pytest.fixture(autouse=True)
def poison_outputs(monkeypatch):
    monkeypatch.setattr(attention_fwd, "POISON_OUTPUTS", True)
    monkeypatch.setattr(attention_bwd, "POISON_OUTPUTS", True)


LAYOUTS = ["default", "compact"]


def _use_layout(layout, monkeypatch):
    """compact: the tensor-core kernels' COMPACT_HEADS variant, for G = 1 too (heads kernels off)."""
    if layout == "compact":
        monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", True)
        monkeypatch.setattr(attention_fwd, "HEADS_KERNEL", False)


def _dev(t):
    return t if t is None or not isinstance(t, torch.Tensor) else t.to(DEVICE)


# --------------------------------------------------------------------------------------------
# a torch version of the core (the kernel's exact function, dropout mask given)
# --------------------------------------------------------------------------------------------
@triton.jit
def _keep_mask_kernel(out_ptr, seed, p, K, GH, GH_PAD: tl.constexpr, KP: tl.constexpr):
    """keep[row, r, j] exactly as the kernels draw it: rand(seed, (row * GH_PAD + r) * K + j) >= p."""
    row = tl.program_id(0).to(tl.int64)
    r = tl.arange(0, GH_PAD)
    j = tl.arange(0, KP)
    offs = (row * GH_PAD + r[:, None]) * K + j[None, :]
    keep = tl.rand(seed, offs.to(tl.int32)) >= p
    tl.store(out_ptr + (row * GH + r[:, None]) * K + j[None, :], keep.to(tl.int8),
             mask=(r[:, None] < GH) & (j[None, :] < K))


def keep_mask(B, M, G, H, K, p, seed, device, dtype=torch.float64):
    """The kernels' dropout mask for inputs of ``dtype`` (the row padding depends on it)."""
    out = torch.zeros(B, M, G * H, K, dtype=torch.int8, device=device)
    if p > 0:
        gh_pad = attention_fwd.rows_pad(G, H, dtype)
        _keep_mask_kernel[(B * M,)](out, int(seed), float(p), K, G * H, GH_PAD=gh_pad,
                                    KP=1 << max(0, (K - 1).bit_length()))
    else:
        out.fill_(1)
    return out.view(B, M, G, H, K).bool()


def core_reference(q_scaled, qhat, kv_proj, q_pose, kv_pose, idx, masked, p=0.0, keep=None):
    """z, sigma, lse, kept of the core in plain torch (autograd), same conventions as the kernel:
    out-of-range indices count as masked, rho in the internal channel order."""
    B, M, G, D = q_scaled.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    N, K = kv_proj.shape[1], idx.shape[2]
    dh = D // H
    masked = masked | (idx < 0) | (idx >= N)
    safe = idx.clamp(0, max(N - 1, 0))
    acc = torch.float64 if q_scaled.dtype == torch.float64 else torch.float32
    with torch.no_grad():
        rel = relative_pose(q_pose, kv_pose, safe)  # in the poses' dtype, as the kernels
        masked = masked | ~torch.isfinite(rel).all(-1)
        rel = rel.masked_fill(masked[..., None], 0.0)
        rho = pose_encoding(rel, d_rpe)[..., internal_rpe_order(d_rpe, q_pose.device)].to(acc)
    kvn = gather_tokens(kv_proj.to(acc), safe)  # [B, M, K, 2D]
    kk_, vv = kvn[..., :D].reshape(B, M, K, H, dh), kvn[..., D:].reshape(B, M, K, H, dh)
    s = torch.einsum("bmghd,bmkhd->bmghk", q_scaled.to(acc).view(B, M, G, H, dh), kk_)
    s = s + torch.einsum("bmghc,bmkc->bmghk", qhat.to(acc), rho)
    mk = masked[:, :, None, None, :].expand_as(s)
    empty = masked.all(-1)[:, :, None, None, None].expand_as(s)
    s = s.masked_fill(mk, -math.inf).masked_fill(empty, 0.0)
    lse = torch.logsumexp(s, -1)
    alpha = torch.softmax(s, -1).masked_fill(mk, 0.0)
    if keep is not None:
        alpha = alpha * keep.to(acc) / (1.0 - p)
    z = torch.einsum("bmghk,bmkhd->bmghd", alpha, vv).reshape(B, M, G, D)
    sigma = torch.einsum("bmghk,bmkc->bmghc", alpha, rho)
    kept = alpha.sum(-1)
    lse = lse.masked_fill(masked.all(-1)[:, :, None, None], -math.inf)
    return z, sigma, lse, kept


def _core_inputs(seed, dtype=torch.float64, B=2, M=5, N=7, D=32, H=2, G=2, k=4, kv_invalid_frac=0.2,
                 q_invalid_frac=0.2):
    scene = make_scene(seed, B=B, M=M, N=N, D=D, G=G, dtype=torch.float64,
                       pose_dtype=torch.float64 if dtype == torch.float64 else torch.float32,
                       kv_invalid_frac=kv_invalid_frac, q_invalid_frac=q_invalid_frac)
    params = make_params(seed, D, dtype=torch.float64)
    with torch.no_grad():
        qs, qh, kvp, _ = project_inputs(scene["q"], scene["kv"], params["in_proj_weight"], params["in_proj_bias"],
                                        params["mlp_rpe.weight"], H)
    leaves = [_dev(t.to(dtype)).detach().clone().requires_grad_() for t in (qs, qh, kvp)]
    scene = {n: _dev(t) for n, t in scene.items()}
    return scene, leaves


def _weighted_loss(outs, seed):
    gen = generator(seed)
    total = 0.0
    for o in outs:
        w = torch.randn(o.shape, generator=gen, dtype=torch.float64).to(device=o.device, dtype=o.dtype)
        total = total + (torch.where(torch.isfinite(o), o, 0.0) * w).sum()
    return total


# --------------------------------------------------------------------------------------------
# gradcheck
# --------------------------------------------------------------------------------------------
@fp64_kernels
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("G", [None, 2], ids=["G1", "G2"])
@pytest.mark.parametrize("fused", [True, False], ids=["fused_knn", "given_knn"])
def test_gradcheck_module_fp64(fused, G, layout, monkeypatch):
    """The whole function (projections, core, output GEMMs) w.r.t. q, kv and all six weights."""
    _use_layout(layout, monkeypatch)
    seed = fresh_seed()
    D, H, k = 32, 2, 3
    scene = make_scene(seed, B=1, M=3, N=5, D=D, G=G, dtype=torch.float64, kv_invalid_frac=0.2)
    scene = {n: _dev(t) for n, t in scene.items()}
    params = {n: _dev(t) for n, t in make_params(seed, D, dtype=torch.float64).items()}
    knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"], backend="reference")
    names = ["in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias", "rpe_weight", "rpe_bias"]
    weights = [params[n] for n in ("in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias",
                                   "mlp_rpe.weight", "mlp_rpe.bias")]
    leaves = [t.clone().requires_grad_() for t in [scene["q"], scene["kv"]] + weights]

    def f(q, kv, *w):
        extra = dict(k=k, kv_invalid=scene["kv_invalid"]) if fused else dict(knn=knn)
        return kk.knarpe_attention(q, kv, scene["q_pose"], scene["kv_pose"], n_head=H, backend="triton",
                                   **dict(zip(names, w)), **extra)

    assert torch.autograd.gradcheck(f, leaves, fast_mode=True), f"seed={seed}"


@fp64_kernels
@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
def test_gradcheck_core_dropout_fixed_seed(deterministic):
    """Forward and backward draw the same dropout mask: the core is differentiable at a fixed
    seed; all four outputs (lse too) are checked."""
    seed = fresh_seed()
    scene, leaves = _core_inputs(seed, B=1, M=3, N=8, D=16, H=1, G=2, k=6)
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], 6, kv_invalid=scene["kv_invalid"],
                                backend="reference")

    def f(qs, qh, kvp):
        return attention_bwd.knarpe_core(qs, qh, kvp, scene["q_pose"], scene["kv_pose"], 6, knn=(idx, masked),
                                         q_invalid=scene["q_invalid"], dropout_p=0.4, seed=seed % 2**31,
                                         deterministic=deterministic)[:4]

    assert torch.autograd.gradcheck(lambda *a: tuple(torch.where(torch.isinf(o), 0.0, o) for o in f(*a)),
                                    leaves, fast_mode=True), f"seed={seed}"


@pytest.mark.parametrize("p", [0.0, 0.3], ids=["no_dropout", "dropout"])
@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("G", [1, 6], ids=["G1", "G6"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16], ids=DTYPE_ID.get)
def test_core_value_node_matches_core_then_value_product(dtype, G, layout, deterministic, p, monkeypatch):
    """KnarpeCoreValue (the core and y = z + W^v_h sigma in one node, whose kernels take Delta =
    dy . y + dkept kept without reading sigma, SIGMA_DELTA=False) against KnarpeCore followed by
    the value product in autograd (the kernels' Delta from z and sigma): y, lse, kept and every
    gradient, W^v's included, with and without attention dropout; in 16-bit dtypes only W^v's
    gradient sees sigma rounded."""
    if dtype == torch.float64 and not ON_CPU_INTERPRETER:
        pytest.skip("float64 kernels: interpreter only")
    _use_layout(layout, monkeypatch)
    seed = fresh_seed()
    H, D, k = 2, 32, 5
    scene, leaves = _core_inputs(seed, dtype=dtype, B=2, M=5, N=9, D=D, H=H, G=G, k=k)
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                backend="reference")
    masked = masked | scene["q_invalid"][:, :, None]
    acc = torch.float64 if dtype == torch.float64 else torch.float32
    d_rpe = leaves[1].shape[-1]
    wv = torch.randn(H, D // H, d_rpe, generator=generator(seed + 2), dtype=torch.float64).to(DEVICE, acc)
    wv.requires_grad_()
    poses = (scene["q_pose"], scene["kv_pose"])
    dropout_seed = seed % 2**31  # the same mask in both

    def core_then_product(qs, qh, kvp, w):
        z, sigma, lse, kept, _, _ = attention_bwd.knarpe_core(qs, qh, kvp, *poses, k, knn=(idx, masked),
                                                              dropout_p=p, seed=dropout_seed, deterministic=deterministic)
        y = torch.baddbmm(z.view(-1, H, D // H).transpose(0, 1), sigma.view(-1, H, d_rpe).transpose(0, 1),
                          w.transpose(1, 2)).transpose(0, 1).reshape(z.shape)
        return y, lse, kept

    def one_node(qs, qh, kvp, w):
        return attention_bwd.KnarpeCoreValue.apply(qs, qh, kvp, *poses, idx, masked, w, p, dropout_seed,
                                                   deterministic)

    results = []
    for fn in (core_then_product, one_node):
        inputs = [t.detach().clone().requires_grad_() for t in leaves + [wv]]
        outs = fn(*inputs)
        grads = torch.autograd.grad(_weighted_loss(list(outs), seed), inputs)
        results.append(([o.detach() for o in outs], grads))
    (outs_a, grads_a), (outs_b, grads_b) = results
    for name, a, b in zip(("y", "lse", "kept"), outs_a, outs_b):  # lse -inf: queries with no neighbour
        assert torch.equal(torch.isfinite(a), torch.isfinite(b)), f"{name} seed={seed}"
        assert rel_err(torch.where(torch.isfinite(b), b, 0.0), torch.where(torch.isfinite(a), a, 0.0)) <= 1e-6, \
            f"{name} seed={seed}"
    # bf16: the gradients come out rounded to bf16, so an fp32 difference in Delta can flip a
    # rounding (one ulp, 2^-8, of an element)
    bounds = {torch.float64: 1e-10, torch.float32: 1e-5, torch.bfloat16: 1e-3}
    for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), grads_a[:3], grads_b[:3]):
        assert not torch.isnan(b).any() and rel_err(b, a) <= bounds[dtype], f"{name} seed={seed}"
    wv_bound = 1e-2 if dtype == torch.bfloat16 else bounds[dtype]  # sigma kept in bf16 for dW^v only
    assert rel_err(grads_b[3], grads_a[3]) <= wv_bound, f"W^v seed={seed}"


# --------------------------------------------------------------------------------------------
# against the reference backend's autograd
# --------------------------------------------------------------------------------------------
def _modules(D, H, dtype, seed, d_rpe=None):
    params = make_params(seed, D, d_rpe=d_rpe, dtype=torch.float64)
    ref = load_params(kk.KnarpeAttention(D, H, d_rpe=d_rpe, backend="reference").double(), params)
    fast = kk.KnarpeAttention(D, H, d_rpe=d_rpe, backend="triton").to(dtype)
    fast.load_state_dict(ref.state_dict())
    ref.load_state_dict({n: t.to(dtype).double() for n, t in fast.state_dict().items()})
    return ref.to(DEVICE), fast.to(DEVICE)


def _grads(module, q, kv, loss_seed, **kwargs):
    q = q.detach().clone().requires_grad_()
    kv = kv.detach().clone().requires_grad_()
    module.zero_grad(set_to_none=True)
    out = module(q, kv, **kwargs)
    selection = None
    if isinstance(out, tuple):
        out, selection = out
    _weighted_loss([out], loss_seed).backward()
    grads = {"q": q.grad, "kv": kv.grad}
    grads.update({n: p.grad for n, p in module.named_parameters()})
    return out, grads, selection


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("fused", [True, False], ids=["fused_knn", "given_knn"])
@pytest.mark.parametrize("G", [None, 6], ids=["G1", "G6"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, pytest.param(torch.float16, marks=pytest.mark.skipif(
    ON_CPU_INTERPRETER, reason="fp16: GPU only (the interpreter's exact dots make it bf16's case again)"))],
    ids=lambda d: DTYPE_ID[d])
def test_grads_match_reference(dtype, G, fused, layout, monkeypatch):
    """Outputs and every gradient against the reference's autograd in float64, on one selection.
    fp16 on the GPU only, with its tensor-core backward kernel on (FP16_TENSOR_CORE_BACKWARD, the
    switch that session 24 turned off and session 26 on again: attention_bwd says why)."""
    _use_layout(layout, monkeypatch)
    monkeypatch.setattr(attention_bwd, "FP16_TENSOR_CORE_BACKWARD", True)
    seed = fresh_seed()
    msg = f"[{DTYPE_ID[dtype]} G={G} fused={fused} {layout} seed={seed}]"
    B, M, N, D, H, k = 2, 7, 9, 32, 2, 5
    scene = make_scene(seed, B=B, M=M, N=N, D=D, G=G, dtype=torch.float64, pose_dtype=torch.float32,
                       kv_invalid_frac=0.2, q_invalid_frac=0.2, spread=4.0)
    gen = generator(seed + 1)
    dist_limit = torch.rand(B, M, generator=gen) * 6.0 + 1.0
    dist_limit[0, 1] = -1.0  # a valid query with no neighbour
    # many queries near one key: keys chosen by many, and far keys chosen by none
    scene["q_pose"][1, :, :2] = scene["kv_pose"][1, 2, :2] + 0.1 * torch.randn(M, 2, generator=gen)
    scene["kv_invalid"][1, 2] = False
    scene["q_invalid"][1, :4] = False
    dist_limit[1] = dist_limit[1].clamp(min=2.0)
    scene["kv_pose"][1, -1, :2] += 100.0
    scene = {n: _dev(t) for n, t in scene.items()}
    ref, fast = _modules(D, H, dtype, seed)
    masks = dict(kv_invalid=scene["kv_invalid"], dist_limit=_dev(dist_limit))
    q, kv = scene["q"].to(dtype), scene["kv"].to(dtype)
    poses = dict(q_pose=scene["q_pose"], kv_pose=scene["kv_pose"])
    if fused:
        out, got, (idx, masked) = _grads(fast, q, kv, seed, k=k, q_invalid=scene["q_invalid"], return_knn=True,
                                         **masks, **poses)
    else:
        idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, backend="reference", **masks)
        out, got, _ = _grads(fast, q, kv, seed, knn=(idx, masked), q_invalid=scene["q_invalid"], **poses)
    # the reference attends over the same selection (as sets: the inputs are tie-free)
    expect_out, expect, _ = _grads(ref, q.double(), kv.double(), seed, knn=(idx, masked),
                                   q_invalid=scene["q_invalid"], **poses)
    assert rel_err(out, expect_out) <= TOL[dtype] / 2, msg
    for name, g in expect.items():
        assert got[name] is not None and got[name].dtype == dtype, f"{msg} {name}"
        err = rel_err(got[name], g)
        assert err <= TOL[dtype], f"{msg} grad {name}: rel err {err:.2e} > {TOL[dtype]:.0e}"
    # keys chosen by no unmasked slot get exactly zero gradient; the test covers both kinds
    chosen = torch.zeros(B, N, dtype=torch.bool, device=idx.device)
    for b in range(B):
        chosen[b, idx[b][~masked[b]]] = True
    assert bool((~chosen).any()) and bool(torch.all(got["kv"][~chosen] == 0)), msg
    counts = torch.stack([torch.bincount(idx[b][~masked[b]], minlength=N) for b in range(B)])
    assert int(counts.max()) >= 4, msg
    assert bool(masked.all(-1).any()), f"{msg} no empty query"


@pytest.mark.parametrize("G", [None, 6], ids=["G1", "G6"])
def test_fp64_poses_with_bf16_features_grads(G):
    """Poses in fp64, features and weights in bf16: the backward rounds the fp64 encodings for its
    dots through fp32, as the forward does (a direct cast was wrong under the interpreter)."""
    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=5, N=9, D=32, G=G, dtype=torch.float64, pose_dtype=torch.float64,
                       kv_invalid_frac=0.2)
    scene = {n: _dev(t) for n, t in scene.items()}
    ref, fast = _modules(32, 2, torch.bfloat16, seed)
    knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], 5, kv_invalid=scene["kv_invalid"], backend="reference")
    q, kv = scene["q"].to(torch.bfloat16), scene["kv"].to(torch.bfloat16)
    poses = dict(q_pose=scene["q_pose"], kv_pose=scene["kv_pose"], knn=knn)
    out, got, _ = _grads(fast, q, kv, seed, **poses)
    expect_out, expect, _ = _grads(ref, q.double(), kv.double(), seed, **poses)
    assert rel_err(out, expect_out) <= TOL[torch.bfloat16], f"seed {seed}"
    for name, g in expect.items():
        assert rel_err(got[name], g) <= TOL[torch.bfloat16], f"seed {seed} grad {name}: {rel_err(got[name], g):.2e}"


@pytest.mark.parametrize("d_rpe", [8, 16, 24])
@pytest.mark.parametrize("G", [None, 6], ids=["G1_tensor_core", "G6"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, pytest.param(torch.float16, marks=pytest.mark.skipif(
    ON_CPU_INTERPRETER, reason="fp16: GPU only (the interpreter's exact dots make it bf16's case again)"))],
    ids=lambda d: DTYPE_ID[d])
def test_narrow_encodings_match_reference(dtype, G, d_rpe, monkeypatch):
    """Encodings narrower than 32 columns, padded to 32 for the dots over them
    (attention_fwd.RPE_U_PAD_MIN): output and every gradient against the reference. On the H200,
    16 columns unpadded gave rel err 0.67-1.0 in fp16 and bf16 (a miscompiled 16-deep dot, which
    the interpreter cannot show); the padding must change no result. G = 1 on the tensor-core
    kernel (the heads kernel has no dots)."""
    monkeypatch.setattr(attention_fwd, "HEADS_KERNEL", False)
    seed = fresh_seed()
    msg = f"[{DTYPE_ID[dtype]} G={G} d_rpe={d_rpe} seed={seed}]"
    B, M, N, D, H, k = 1, 5, 11, 32, 2, 6
    scene = make_scene(seed, B=B, M=M, N=N, D=D, G=G, dtype=torch.float64, pose_dtype=torch.float32,
                       kv_invalid_frac=0.2, spread=4.0)
    scene = {n: _dev(t) for n, t in scene.items()}
    ref, fast = _modules(D, H, dtype, seed, d_rpe=d_rpe)
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                backend="reference")
    q, kv = scene["q"].to(dtype), scene["kv"].to(dtype)
    poses = dict(q_pose=scene["q_pose"], kv_pose=scene["kv_pose"], knn=(idx, masked))
    out, got, _ = _grads(fast, q, kv, seed, **poses)
    expect_out, expect, _ = _grads(ref, q.double(), kv.double(), seed, **poses)
    assert rel_err(out, expect_out) <= TOL[dtype] / 2, msg
    for name, g in expect.items():
        err = rel_err(got[name], g)
        assert err <= TOL[dtype], f"{msg} grad {name}: rel err {err:.2e} > {TOL[dtype]:.0e}"


def test_fp16_tensor_core_backward_switched_off_uses_the_torch_core(monkeypatch, caplog):
    """With FP16_TENSOR_CORE_BACKWARD off, GPU fp16 calls (interpreter_on False here) compute the
    tensor-core backward with the torch core, saying so once; the gradients equal the kernel's
    (interpreter) to fp16 rounding."""
    import logging

    monkeypatch.setattr(attention_bwd, "FP16_TENSOR_CORE_BACKWARD", False)

    seed = fresh_seed()
    k = 6
    scene, leaves = _core_inputs(seed, dtype=torch.float16, B=2, M=4, N=11, D=32, H=2, G=6, k=k)
    knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"], backend="reference")

    def grads():
        outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], k, knn=knn,
                                         q_invalid=scene["q_invalid"])
        return torch.autograd.grad(_weighted_loss(outs[:4], seed), leaves)

    monkeypatch.setattr(attention_fwd, "TORCH_CORE_FALLBACK", {})
    if ON_CPU_INTERPRETER:
        kernel = grads()  # the interpreter runs the kernel
        assert not attention_fwd.TORCH_CORE_FALLBACK
        monkeypatch.setattr(attention_bwd, "interpreter_on", lambda: False)  # as on the GPU
    with caplog.at_level(logging.WARNING, logger="knarpe_kernels"):
        fallback = grads()
    assert [kind for kind, _ in attention_fwd.TORCH_CORE_FALLBACK] == ["backward"]
    assert any("fp16 tensor-core backward" in r.getMessage() for r in caplog.records)
    for i, name in enumerate(("q_scaled", "qhat", "kv_proj")):
        assert fallback[i].dtype == torch.float16 and torch.isfinite(fallback[i]).all(), name
        if ON_CPU_INTERPRETER:  # on the GPU: test_grads_match_reference's fp16 rows check the kernel
            err = rel_err(fallback[i], kernel[i])
            assert err <= 1e-2, f"grad {name}: {err:.2e} seed={seed}"


# --------------------------------------------------------------------------------------------
# dropout
# --------------------------------------------------------------------------------------------
def test_dropout_keep_rate():
    """Flat logits: kept = (#kept) / (n (1 - p)), so mean(kept) (1 - p) is the keep rate."""
    p, B, M, G, H, D, N, k = 0.3, 1, 16, 4, 2, 32, 32, 32
    qs = torch.zeros(B, M, G, D, device=DEVICE)
    qh = torch.zeros(B, M, G, H, D, device=DEVICE)
    kvp = torch.randn(B, N, 2 * D, device=DEVICE)
    q_pose, kv_pose = torch.randn(B, M, 3, device=DEVICE), torch.randn(B, N, 3, device=DEVICE)
    seed = fresh_seed() % 2**31
    knn = (torch.arange(k, device=DEVICE).expand(B, M, k).contiguous(),
           torch.zeros(B, M, k, dtype=torch.bool, device=DEVICE))

    def core(s):
        return attention_fwd.attention_core_forward(qs, qh, kvp, q_pose, kv_pose, k, knn=knn, dropout_p=p, seed=s)[3]

    kept = core(seed)
    rate = float(kept.mean()) * (1 - p)
    n = kept.numel() * k
    bound = 6 * math.sqrt(p * (1 - p) / n)  # 6 sigma
    assert abs(rate - (1 - p)) <= bound, f"keep rate {rate:.4f} vs {1 - p} (+-{bound:.4f}), seed={seed}"
    kept2, kept3 = core(seed), core(seed + 1)
    assert torch.equal(kept, kept2) and not torch.equal(kept, kept3)
    # the mask the test rebuilds is the kernel's: same rate per row
    keep = keep_mask(B, M, G, H, k, p, seed, DEVICE)
    assert torch.allclose(keep.sum(-1).double() / (k * (1 - p)), kept.double(), rtol=1e-5, atol=1e-6)


@fp64_kernels
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("G", [1, 3], ids=["G1", "G3"])
@pytest.mark.parametrize("splits", [1, 2], ids=["whole_lists", "split_lists"])
@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
def test_dropout_core_matches_masked_reference(deterministic, splits, G, layout, monkeypatch):
    """Outputs and gradients of the core with dropout against torch with the same mask (fp64);
    k = 18 > BLOCK_K spans two chunks (split_lists: over two programs, merged by log-sum-exp).
    G = 1 runs the forward's heads kernel (default layout), whose dropout mask the backward must
    regenerate."""
    _use_layout(layout, monkeypatch)
    monkeypatch.setattr(attention_fwd, "SPLITS", splits)
    monkeypatch.setattr(attention_fwd, "SPLIT_ALIGN", 16)
    seed = fresh_seed()
    p, k = 0.35, 18
    scene, leaves = _core_inputs(seed, B=2, M=4, N=20, D=32, H=2, G=G, k=k)
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                backend="reference")
    masked = masked | scene["q_invalid"][:, :, None]
    kseed = seed % 2**31
    outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], k, knn=(idx, masked),
                                     dropout_p=p, seed=kseed, deterministic=deterministic)[:4]
    got = torch.autograd.grad(_weighted_loss(outs, seed), leaves)
    keep = keep_mask(2, 4, G, 2, k, p, kseed, DEVICE)
    ref_leaves = [t.detach().clone().requires_grad_() for t in leaves]
    expect_outs = core_reference(*ref_leaves, scene["q_pose"], scene["kv_pose"], idx, masked, p=p, keep=keep)
    expect = torch.autograd.grad(_weighted_loss(expect_outs, seed), ref_leaves)
    for name, a, b in zip(("z", "sigma", "lse", "kept"), outs, expect_outs):
        assert rel_err(torch.where(torch.isinf(a), 0.0, a), torch.where(torch.isinf(b), 0.0, b)) <= 1e-12, \
            f"{name} seed={seed}"
        assert torch.equal(torch.isinf(a), torch.isinf(b)), f"{name} seed={seed}"
    for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), got, expect):
        assert rel_err(a, b) <= 1e-12, f"grad {name}: {rel_err(a, b):.2e} seed={seed}"


@pytest.mark.parametrize("p", [0.0, 0.35], ids=["no_dropout", "dropout"])
@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
def test_fp32_group_backward_runs_compact_first_and_both_layouts_match_torch(deterministic, p, monkeypatch):
    """v38: an fp32 G > 1 backward launches the compact layout first (COMPACT_FP32_BACKWARD), the
    block-diagonal one only as its fallback or with the switch off; both give the torch core's
    gradients (fp64, the kernels' dropout mask), with masked slots and queries with no neighbour."""
    seed = fresh_seed()
    G, H, k = 3, 2, 18
    scene, leaves = _core_inputs(seed, dtype=torch.float32, B=2, M=4, N=20, D=32, H=H, G=G, k=k)
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                backend="reference")
    masked = masked | scene["q_invalid"][:, :, None]
    masked[0, 1] = True  # a query with no neighbour
    kseed = seed % 2**31
    launched = []
    original = attention_fwd.launch_tensor_core

    def recording(kind, key, variants, launch):
        variant = original(kind, key, variants, launch)
        launched.append((kind, variant))
        return variant
    monkeypatch.setattr(attention_fwd, "launch_tensor_core", recording)
    grads = {}
    for compact_first in (True, False):
        monkeypatch.setattr(attention_fwd, "COMPACT_FP32_BACKWARD", compact_first)
        launched.clear()
        outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], k, knn=(idx, masked),
                                         dropout_p=p, seed=kseed, deterministic=deterministic)[:4]
        grads[compact_first] = torch.autograd.grad(_weighted_loss(outs, seed), leaves)
        assert ("backward", (compact_first, "ieee")) in launched, launched
        assert ("forward", (False, "ieee")) in launched, launched  # the forward keeps its order
    keep = keep_mask(2, 4, G, H, k, p, kseed, DEVICE, dtype=torch.float32) if p > 0 else None
    ref_leaves = [t.detach().double().requires_grad_() for t in leaves]
    expect_outs = core_reference(*ref_leaves, scene["q_pose"].double(), scene["kv_pose"].double(), idx, masked,
                                 p=p, keep=keep)
    expect = torch.autograd.grad(_weighted_loss(expect_outs, seed), ref_leaves)
    for name, a, b, e in zip(("q_scaled", "qhat", "kv_proj"), grads[True], grads[False], expect):
        assert torch.isfinite(a).all() and torch.isfinite(b).all(), f"grad {name} seed={seed}"
        assert rel_err(a, e) <= TOL[torch.float32], f"compact grad {name}: {rel_err(a, e):.2e} seed={seed}"
        assert rel_err(b, e) <= TOL[torch.float32], f"block grad {name}: {rel_err(b, e):.2e} seed={seed}"
        assert rel_err(a, b) <= 1e-5, f"layouts differ in grad {name}: {rel_err(a, b):.2e} seed={seed}"


def test_backward_variant_order(monkeypatch):
    """v38's order: compact first only for fp32 "ieee" dots at G > 1; G = 1, 16-bit, tf32 and
    3xTF32 dots keep the forward's order; the switch (bench_ab's "whole+pre-v38") restores it."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from benchmarks.bench_ab import FP32_ONLY, VARIANT_KNOBS, kernel_knobs

    monkeypatch.setattr(attention_fwd, "interpreter_on", lambda: False)
    monkeypatch.setattr(attention_fwd, "COMPACT_HEADS", False)
    monkeypatch.setattr(attention_fwd, "FP32_TENSOR_CORE_DOTS", False)
    tf32 = torch.backends.cuda.matmul.allow_tf32  # a property of torch's cuBLAS module: set and restore
    try:
        torch.backends.cuda.matmul.allow_tf32 = False
        assert attention_fwd.backward_variants(6, 256, 4, torch.float32) == ((True, "ieee"), (False, "ieee"))
        assert attention_fwd.backward_variants(1, 256, 4, torch.float32) == ((False, "ieee"), (True, "ieee"))
        assert attention_fwd.backward_variants(6, 256, 4, torch.bfloat16) == (
            attention_fwd.tensor_core_variants(256, 4, torch.bfloat16))
        assert attention_fwd.backward_variants(6, 48, 4, torch.float32) == ((False, "ieee"),)  # no compact
        monkeypatch.setattr(attention_fwd, "FP32_TENSOR_CORE_DOTS", True)
        assert attention_fwd.backward_variants(6, 256, 4, torch.float32) == (
            (False, "tf32x3"), (True, "tf32x3"), (True, "ieee"))
        monkeypatch.setattr(attention_fwd, "FP32_TENSOR_CORE_DOTS", False)
        with kernel_knobs(VARIANT_KNOBS["whole+pre-v38"]):  # bench_ab's A/B variant: the switch off
            assert attention_fwd.backward_variants(6, 256, 4, torch.float32) == ((False, "ieee"), (True, "ieee"))
        assert attention_fwd.COMPACT_FP32_BACKWARD and "whole+pre-v38" in FP32_ONLY
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32


def _check_split_lists_match_whole_lists(splits, p, dtype, G, M, monkeypatch):
    """The backward with each query's k slots walked by ``splits`` programs (BACKWARD_SPLITS;
    splits of SPLIT_ALIGN slots, the largest BLOCK_K the device's launches may use: 16 on the
    interpreter with k = 37, 32 on CUDA, where the 16-bit and tf32 dots run 32-slot chunks, with
    k = 70; so the last split is short):
    dq and dq-hat summed by fp32 atomics, one cast for all three gradients. Against the same
    kernel on whole lists (fp32 sums in another order: fp32 1e-5; fp64 1e-12) and, in fp64, the
    torch core with the kernel's dropout mask; queries with no neighbour and invalid keys
    included."""
    if dtype == torch.float64 and not ON_CPU_INTERPRETER:
        pytest.skip("float64 kernels: interpreter only (CPU, CI)")
    align = attention_fwd.split_block_multiple(torch.device(DEVICE))
    monkeypatch.setattr(attention_fwd, "SPLIT_ALIGN", align)
    seed = fresh_seed()
    k = 37 if align == 16 else 70
    scene, leaves = _core_inputs(seed, dtype=dtype, B=2, M=M, N=k + 7, D=32, H=2, G=G, k=k)
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                backend="reference")
    masked = masked | scene["q_invalid"][:, :, None]
    kseed = seed % 2**31
    grads = {}
    for count in (1, splits):
        monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", count)
        assert attention_bwd.heads_backward_splits(2, M, k, torch.device(DEVICE))[0] == count
        outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], k, knn=(idx, masked),
                                         dropout_p=p, seed=kseed, deterministic=False)[:4]
        grads[count] = torch.autograd.grad(_weighted_loss(outs, seed), leaves)
    tol = {torch.float64: 1e-12, torch.float32: 1e-5, torch.bfloat16: 1e-2}[dtype]
    for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), grads[splits], grads[1]):
        assert a.dtype == b.dtype and torch.isfinite(a).all(), f"grad {name} seed={seed}"
        assert rel_err(a, b) <= tol, f"grad {name}: {rel_err(a, b):.2e} seed={seed}"
    if dtype == torch.float64:
        keep = keep_mask(2, M, G, 2, k, p, kseed, DEVICE) if p > 0 else None
        ref_leaves = [t.detach().clone().requires_grad_() for t in leaves]
        expect_outs = core_reference(*ref_leaves, scene["q_pose"], scene["kv_pose"], idx, masked, p=p, keep=keep)
        expect = torch.autograd.grad(_weighted_loss(expect_outs, seed), ref_leaves)
        for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), grads[splits], expect):
            assert rel_err(a, b) <= 1e-12, f"grad {name} vs torch: {rel_err(a, b):.2e} seed={seed}"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16], ids=DTYPE_ID.get)
@pytest.mark.parametrize("p", [0.0, 0.35], ids=["no_dropout", "dropout"])
@pytest.mark.parametrize("splits", [2, 3], ids=["x2", "x3"])
def test_backward_split_lists_match_whole_lists(splits, p, dtype, monkeypatch):
    """G = 1: the heads kernel splits by default (v20)."""
    _check_split_lists_match_whole_lists(splits, p, dtype, 1, 4, monkeypatch)


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16], ids=DTYPE_ID.get)
@pytest.mark.parametrize("p", [0.0, 0.35], ids=["no_dropout", "dropout"])
@pytest.mark.parametrize("layout", ["default", "compact"])
def test_group_backward_split_lists_match_whole_lists(layout, p, dtype, monkeypatch):
    """G = 3, the anchor decoder's tensor-core query kernel, with GROUP_BACKWARD_SPLITS (v23, an
    option), in both layouts; three splits."""
    _use_layout(layout, monkeypatch)
    monkeypatch.setattr(attention_bwd, "GROUP_BACKWARD_SPLITS", True)
    _check_split_lists_match_whole_lists(3, p, dtype, 3, 3, monkeypatch)


def test_backward_split_count_rule(monkeypatch):
    """The heuristic (the default) splits only where B * M programs leave SMs idle, and never on
    the interpreter unless forced; forced counts clip to whole chunks."""
    cuda = torch.device("cuda")
    monkeypatch.setattr(attention_fwd, "sm_count", lambda device: 132)
    monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", None)
    assert attention_bwd.heads_backward_splits(1, 1024, 36, cuda) == (1, 36)  # intra-map: whole lists
    assert attention_bwd.heads_backward_splits(1, 64, 144, cuda) == (5, 32)  # agents to all tokens
    assert attention_bwd.heads_backward_splits(1, 40, 36, cuda) == (2, 32)
    assert attention_bwd.heads_backward_splits(1, 64, 20, cuda) == (1, 20)  # one chunk: nothing to split
    assert attention_bwd.heads_backward_splits(1, 5, 144, torch.device("cpu")) == (1, 144)
    monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", 3)
    assert attention_bwd.heads_backward_splits(1, 1024, 144, cuda) == (3, 64)
    assert attention_bwd.heads_backward_splits(1, 5, 40, torch.device("cpu")) == (2, 32)
    monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", 1)
    assert attention_bwd.heads_backward_splits(1, 5, 144, cuda) == (1, 144)
    # the heads kernels' autotune grid class: several waves of programs (a map layer) or few
    assert attention_fwd.many_programs(1024, cuda) and attention_fwd.many_programs(528, cuda)
    assert not attention_fwd.many_programs(64 * 5, cuda) and not attention_fwd.many_programs(4096, torch.device("cpu"))
    # splits shorter than a launch's chunk would overlap (each walks BLOCK_K slots from its start):
    # 16-slot splits pass on the interpreter (BLOCK_K <= 16), and are refused on CUDA (up to 32)
    monkeypatch.setattr(attention_fwd, "SPLIT_ALIGN", 16)
    monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", 3)
    assert attention_bwd.heads_backward_splits(1, 5, 40, torch.device("cpu")) == (3, 16)
    with pytest.raises(RuntimeError, match="SPLIT_ALIGN = 16 is not a multiple of 32"):
        attention_bwd.heads_backward_splits(1, 5, 40, cuda)


# --------------------------------------------------------------------------------------------
# no tensor-core variant fits the GPU: the core runs through the torch reference
# --------------------------------------------------------------------------------------------
class _NeverFits:
    """A jit kernel whose every launch needs more shared memory than the GPU has."""

    def __init__(self, kernel):
        self.kernel = kernel

    def __getitem__(self, grid):
        def run(*args, **kwargs):
            from triton.runtime.errors import OutOfResources

            raise OutOfResources(120 * 1024, 99 * 1024, "shared memory")
        return run


def test_dropout_keep_mask_is_the_kernels_mask():
    """The library's mask kernel (for the torch fallback) against this file's own rebuild of the
    kernels' Philox offsets, for both row paddings."""
    seed = fresh_seed() % 2**31
    for G, H, dtype in ((6, 2, torch.float32), (1, 4, torch.bfloat16), (3, 1, torch.float32)):
        got = attention_fwd.dropout_keep_mask(attention_fwd.seed_tensor(seed, DEVICE), 2, 3, G, H, 37, 0.3, dtype,
                                              DEVICE)
        assert got.dtype == torch.bool and got.shape == (2, 3, G, H, 37)
        assert torch.equal(got, keep_mask(2, 3, G, H, 37, 0.3, seed, DEVICE, dtype=dtype)), f"seed={seed} G={G}"


@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
@pytest.mark.parametrize("fused", [True, False], ids=["fused_knn", "given_knn"])
def test_torch_core_when_no_kernel_variant_fits(fused, deterministic, monkeypatch, caplog):
    """A launch that no tensor-core variant fits (a GPU with less shared memory than the shape
    needs, e.g. the fp32 G = 6 backward on sm_89) is computed by the torch reference with the
    kernels' dropout mask: outputs, selection and gradients equal the kernels' own (fp32), a
    warning says so once per launch key, and the deterministic key pass stays bitwise repeatable."""
    import logging

    seed = fresh_seed()
    p, k = 0.3, 7
    scene, leaves = _core_inputs(seed, dtype=torch.float32, B=2, M=4, N=11, D=32, H=2, G=6, k=k)
    if fused:
        extra = dict(kv_invalid=scene["kv_invalid"], dist_limit=scene["q_pose"].new_full((2, 4), 6.0))
    else:
        extra = dict(knn=kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                       backend="reference"))

    def run():
        outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], k, q_invalid=scene["q_invalid"],
                                         dropout_p=p, seed=seed % 2**31, deterministic=deterministic, **extra)
        return outs, torch.autograd.grad(_weighted_loss(outs[:4], seed), leaves)

    kernel_outs, kernel_grads = run()
    monkeypatch.setattr(attention_fwd, "_knarpe_fwd_jit", _NeverFits(attention_fwd._knarpe_fwd_jit))
    monkeypatch.setattr(attention_bwd, "_bwd_query_jit", _NeverFits(attention_bwd._bwd_query_jit))
    monkeypatch.setattr(attention_fwd, "TENSOR_CORE_TOO_BIG", {})
    monkeypatch.setattr(attention_fwd, "TORCH_CORE_FALLBACK", {})
    with caplog.at_level(logging.WARNING, logger="knarpe_kernels"):
        torch_outs, torch_grads = run()
        again_outs, again_grads = run()
    for name, a, b in zip(("z", "sigma", "lse", "kept"), torch_outs, kernel_outs):
        assert torch.equal(torch.isinf(a), torch.isinf(b)), f"{name} seed={seed}"
        assert rel_err(torch.where(torch.isinf(a), 0.0, a), torch.where(torch.isinf(b), 0.0, b)) <= 1e-5, \
            f"{name} seed={seed}"
    assert torch.equal(torch_outs[4], kernel_outs[4]) and torch.equal(torch_outs[5], kernel_outs[5]), \
        f"selection seed={seed}"
    for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), torch_grads, kernel_grads):
        assert torch.isfinite(a).all() and rel_err(a, b) <= 1e-5, f"grad {name}: {rel_err(a, b):.2e} seed={seed}"
    if deterministic:
        assert all(torch.equal(a, b) for a, b in zip(torch_grads, again_grads)), f"seed={seed}"
    fallbacks = [r.getMessage() for r in caplog.records if "torch reference instead" in r.getMessage()]
    assert len(fallbacks) == 2, fallbacks  # forward and backward, once each for the two calls
    assert "forward tensor-core kernel" in fallbacks[0] and "Required: 122880" in fallbacks[0]
    assert "backward tensor-core kernel" in fallbacks[1]
    assert {kind for kind, _ in attention_fwd.TORCH_CORE_FALLBACK} == {"forward", "backward"}


# --------------------------------------------------------------------------------------------
# the core: NaN never leaks, duplicates, partial requires_grad
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fused", [True, False], ids=["fused_knn", "given_knn"])
@pytest.mark.parametrize("deterministic", [False, True], ids=["atomic", "deterministic"])
def test_core_nan_features_do_not_leak(fused, deterministic):
    """NaN in the projected features of invalid keys / invalid queries changes nothing else."""
    seed = fresh_seed()
    k = 4
    scene, leaves = _core_inputs(seed, dtype=torch.float32, B=2, M=6, N=8, G=2, k=k, kv_invalid_frac=0.3,
                                 q_invalid_frac=0.3)
    kv_inv, q_inv = scene["kv_invalid"], scene["q_invalid"]
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=kv_inv, backend="reference")
    poisoned = [t.detach().clone() for t in leaves]
    poisoned[0][q_inv] = math.nan
    poisoned[1][q_inv] = math.nan
    poisoned[2][kv_inv] = math.nan
    poisoned = [t.requires_grad_() for t in poisoned]
    knn = None if fused else (idx, masked)
    outs = attention_bwd.knarpe_core(*poisoned, scene["q_pose"], scene["kv_pose"], k, knn=knn, kv_invalid=kv_inv,
                                     q_invalid=q_inv, deterministic=deterministic)
    got = torch.autograd.grad(_weighted_loss(outs[:4], seed), poisoned)
    eff = masked | q_inv[:, :, None]
    ref_leaves = [t.detach().clone().requires_grad_() for t in leaves]
    expect_outs = core_reference(*ref_leaves, scene["q_pose"], scene["kv_pose"], idx, eff)
    expect = torch.autograd.grad(_weighted_loss(expect_outs, seed), ref_leaves)
    assert torch.equal(outs[5], eff), f"seed={seed}"
    for name, a, b in zip(("z", "sigma", "kept"), (outs[0], outs[1], outs[3]),
                          (expect_outs[0], expect_outs[1], expect_outs[3])):
        assert rel_err(a, b) <= 1e-5, f"{name} seed={seed}"
    for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), got, expect):
        assert bool(torch.isfinite(a).all()), f"grad {name} not finite, seed={seed}"
        assert rel_err(a, b) <= 1e-4, f"grad {name}: {rel_err(a, b):.2e} seed={seed}"
    assert bool(torch.all(got[2][kv_inv] == 0)) and bool(torch.all(got[0][q_inv] == 0))


@fp64_kernels
def test_core_duplicate_and_out_of_range_indices():
    """A reused selection may name one key twice in a query's list (both slots count) and hold
    out-of-range indices (skipped, as the forward does)."""
    seed = fresh_seed()
    scene, leaves = _core_inputs(seed, B=1, M=3, N=6, D=16, H=1, G=1, k=5, kv_invalid_frac=0.0,
                                 q_invalid_frac=0.0)
    idx = _dev(torch.tensor([[[1, 1, 3, 1, 9], [0, -2, 0, 5, 5], [2, 2, 2, 2, 2]]]))
    masked = _dev(torch.tensor([[[False, False, False, True, False], [False] * 5, [False, True] * 2 + [False]]]))
    res = []
    for det in (False, True):
        outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], 5, knn=(idx, masked),
                                         deterministic=det)[:4]
        res.append(torch.autograd.grad(_weighted_loss(outs, seed), leaves))
    ref_leaves = [t.detach().clone().requires_grad_() for t in leaves]
    expect = torch.autograd.grad(_weighted_loss(core_reference(*ref_leaves, scene["q_pose"], scene["kv_pose"],
                                                               idx, masked), seed), ref_leaves)
    for got in res:
        for a, b in zip(got, expect):
            assert rel_err(a, b) <= 1e-12, f"seed={seed}"


@fp64_kernels
def test_core_partial_requires_grad_and_unused_outputs():
    seed = fresh_seed()
    scene, (qs, qh, kvp) = _core_inputs(seed, B=1, M=3, N=6, D=16, H=1, G=1, k=3)
    qs, qh = qs.detach(), qh.detach()
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], 3, backend="reference")
    z = attention_bwd.knarpe_core(qs, qh, kvp, scene["q_pose"], scene["kv_pose"], 3, knn=(idx, masked))[0]
    (g,) = torch.autograd.grad(z.sum(), [kvp])
    ref = core_reference(qs, qh, kvp, scene["q_pose"], scene["kv_pose"], idx, masked)[0]
    (expect,) = torch.autograd.grad(ref.sum(), [kvp])
    assert rel_err(g, expect) <= 1e-12, f"seed={seed}"


@fp64_kernels
def test_double_backward_raises():
    scene, leaves = _core_inputs(fresh_seed(), B=1, M=2, N=4, D=16, H=1, G=1, k=2)
    z = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], 2)[0]
    (g,) = torch.autograd.grad((z * z).sum(), [leaves[0]], create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable|twice"):
        g.sum().backward()


def test_empty_sizes_backward():
    fast = kk.KnarpeAttention(32, 2, backend="triton").to(DEVICE)
    for M, N in [(0, 5), (4, 0)]:
        q = torch.randn(2, M, 32, device=DEVICE, requires_grad=True)
        kv = torch.randn(2, N, 32, device=DEVICE, requires_grad=True)
        out = fast(q, kv, torch.randn(2, M, 3, device=DEVICE), torch.randn(2, N, 3, device=DEVICE), 3)
        out.sum().backward()
        assert q.grad.shape == q.shape and kv.grad.shape == kv.shape
        assert bool(torch.all(q.grad == 0)) and bool(torch.all(kv.grad == 0))
        fast.zero_grad()


# --------------------------------------------------------------------------------------------
# the deterministic scatter
# --------------------------------------------------------------------------------------------
def test_transposed_neighbours_csr():
    idx = _dev(torch.tensor([[[2, 0, 2], [1, 2, 7]], [[0, 0, 1], [1, -1, 3]]]))
    masked = _dev(torch.tensor([[[False, True, False], [False, False, False]], [[False] * 3, [False, False, True]]]))
    order, offsets = attention_bwd.transposed_neighbours(idx, masked, 3)
    pairs = {key: order[offsets[key]:offsets[key + 1]].tolist() for key in range(6)}
    # flat slot = (b * M + m) * K + slot, in ascending order per key b * N + j
    assert pairs == {0: [], 1: [3], 2: [0, 2, 4], 3: [6, 7], 4: [8, 9], 5: []}


def test_deterministic_matches_atomic():
    """Both scatters, through the module (fused KNN, G = 6): equal up to fp32 summation order;
    torch.use_deterministic_algorithms selects the deterministic one."""
    seed = fresh_seed()
    D, H, k = 32, 2, 6
    scene = make_scene(seed, B=2, M=6, N=8, D=D, G=6, dtype=torch.float32, kv_invalid_frac=0.2)
    scene = {n: _dev(t) for n, t in scene.items()}
    _, fast = _modules(D, H, torch.float32, seed)
    args = dict(q_pose=scene["q_pose"], kv_pose=scene["kv_pose"], k=k, kv_invalid=scene["kv_invalid"])
    calls = []
    real = attention_bwd.attention_core_backward

    def spy(*a, **kw):
        calls.append(kw["deterministic"])
        return real(*a, **kw)

    attention_bwd.attention_core_backward = spy
    try:
        _, atomic, _ = _grads(fast, scene["q"], scene["kv"], seed, **args)
        was = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(True)
        try:
            _, det, _ = _grads(fast, scene["q"], scene["kv"], seed, **args)
        finally:
            torch.use_deterministic_algorithms(was)
        # the functional API's explicit switch
        q = scene["q"].clone().requires_grad_()
        weights = dict(in_proj_weight=fast.in_proj_weight, in_proj_bias=fast.in_proj_bias,
                       out_proj_weight=fast.out_proj_weight, out_proj_bias=fast.out_proj_bias,
                       rpe_weight=fast.mlp_rpe.weight, rpe_bias=fast.mlp_rpe.bias)
        out = kk.knarpe_attention(q, scene["kv"], n_head=H, backend="triton", deterministic=True, **weights, **args)
        (dq,) = torch.autograd.grad(_weighted_loss([out], seed), [q])
    finally:
        attention_bwd.attention_core_backward = real
    assert calls == [False, True, True]
    assert rel_err(dq, atomic["q"]) <= 1e-6, f"seed={seed}"
    for name in atomic:
        assert rel_err(det[name], atomic[name]) <= 1e-6, f"{name} seed={seed}"


CHUNKS = [("dh32_chunk16", 64, 2, 16), ("dh32_whole", 64, 2, 0), ("dh16_chunk16", 64, 4, 16),
          ("dh64_chunk32", 128, 2, 32)]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("case_id,D,H,chunk", CHUNKS, ids=[c[0] for c in CHUNKS])
def test_fma_dot_chunks_change_no_result(case_id, D, H, chunk, layout, monkeypatch):
    """fp32 "ieee" dots over DOT_CHUNK columns at a time (attention_fwd.chunked_row_dots: the
    logits, forward and backward, and the backward's da) give what whole-width dots give, up to
    fp32 summation order, outputs and gradients; dead query rows may hold NaN (never read)."""
    _use_layout(layout, monkeypatch)
    seed = fresh_seed()
    k = 9
    scene, leaves = _core_inputs(seed, dtype=torch.float32, B=2, M=5, N=13, D=D, H=H, G=6, k=k,
                                 kv_invalid_frac=0.2, q_invalid_frac=0.3)
    q_inv = scene["q_invalid"]
    leaves = [t.detach().clone() for t in leaves]
    leaves[0][q_inv] = math.nan
    idx, masked = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                backend="reference")
    calls = []
    real = attention_fwd.fma_dot_chunk
    monkeypatch.setattr(attention_fwd, "fma_dot_chunk", lambda *a: calls.append(real(*a)) or calls[-1])

    def run(fma_chunk):
        monkeypatch.setattr(attention_fwd, "FMA_DOT_CHUNK", fma_chunk)
        x = [t.detach().clone().requires_grad_() for t in leaves]
        outs = attention_bwd.knarpe_core(*x, scene["q_pose"], scene["kv_pose"], k, knn=(idx, masked),
                                         q_invalid=q_inv)
        return outs[:4], torch.autograd.grad(_weighted_loss(outs[:4], seed), x)

    calls.clear()
    outs, grads = run(chunk)
    assert calls == [min(chunk, D // H)] * 2, calls  # forward, backward
    want_outs, want_grads = run(32 if chunk == 0 else 0)
    msg = f"[{case_id} {layout} seed={seed}]"
    for name, a, b in zip(("z", "sigma", "lse", "kept"), outs, want_outs):
        assert torch.equal(torch.isinf(a), torch.isinf(b)), f"{msg} {name}"
        fin = torch.isfinite(b)
        assert rel_err(a[fin], b[fin]) <= 1e-6, f"{msg} {name}: {rel_err(a[fin], b[fin]):.2e}"
    for name, a, b in zip(("q_scaled", "qhat", "kv_proj"), grads, want_grads):
        assert bool(torch.isfinite(a).all()), f"{msg} grad {name}"
        assert rel_err(a, b) <= 1e-6, f"{msg} grad {name}: {rel_err(a, b):.2e}"


def test_fma_dot_chunk_choice():
    chunk = attention_fwd.fma_dot_chunk
    assert attention_fwd.FMA_DOT_CHUNK == 16  # v35's default (session 49)
    assert chunk(torch.float32, "ieee", 64) == 16 and chunk(torch.float64, "ieee", 128) == 16
    assert chunk(torch.float32, "ieee", 16) == 16 and chunk(torch.float32, "ieee", 48) == 16
    assert chunk(torch.float32, "ieee", 24) == 0  # no 16-deep chunk divides it: whole-width dots
    assert chunk(torch.float32, "tf32x3", 64) == 0 and chunk(torch.bfloat16, "tf32", 64) == 0


def test_chunked_tensor_core_dots_knob(monkeypatch):
    """v34's option: 3xTF32 / tf32 logits dots chunked like the "ieee" ones, never 16-bit ones; the
    launch keys carry the knob, so a variant refused under one setting is tried under the other."""
    monkeypatch.setattr(attention_fwd, "CHUNKED_TENSOR_CORE_DOTS", True)
    chunk = attention_fwd.fma_dot_chunk
    # tensor-core chunks are never below 32 columns (16 were wrong on the H200), "ieee" ones may be
    assert chunk(torch.float32, "tf32x3", 64) == 32 and chunk(torch.float32, "tf32", 64) == 32
    assert chunk(torch.float32, "tf32x3", 48) == 0 and chunk(torch.float32, "tf32x3", 16) == 0
    assert chunk(torch.bfloat16, "tf32", 64) == 0 and chunk(torch.float32, "ieee", 64) == 16
    monkeypatch.setattr(attention_fwd, "FMA_DOT_CHUNK", 32)
    assert chunk(torch.float32, "tf32x3", 128) == 32 and chunk(torch.float32, "ieee", 64) == 32
    on = attention_fwd.dot_chunk_knobs()
    monkeypatch.setattr(attention_fwd, "CHUNKED_TENSOR_CORE_DOTS", False)
    assert attention_fwd.dot_chunk_knobs() != on


@pytest.mark.skipif(not torch.cuda.is_available() or ON_CPU_INTERPRETER,
                    reason="bitwise run-to-run reproducibility is only meaningful on a GPU")
def test_deterministic_bitwise_reproducible_cuda():
    seed = fresh_seed()
    scene, leaves = _core_inputs(seed, dtype=torch.float32, B=4, M=256, N=300, D=128, H=4, G=6, k=48)
    grads = []
    for _ in range(3):
        outs = attention_bwd.knarpe_core(*leaves, scene["q_pose"], scene["kv_pose"], 48,
                                         kv_invalid=scene["kv_invalid"], q_invalid=scene["q_invalid"],
                                         deterministic=True)
        grads.append(torch.autograd.grad(_weighted_loss(outs[:4], seed), leaves))
    for g in grads[1:]:
        for a, b in zip(g, grads[0]):
            assert torch.equal(a, b), f"seed={seed}"


@pytest.mark.skipif(ON_CPU_INTERPRETER, reason="CUDA only")
def test_float64_on_cuda_is_refused_with_the_reason():
    """backend="triton" with float64 CUDA tensors fails before any kernel, naming why and the
    way out; "auto" picks the reference there and computes."""
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=3, N=5, D=32, dtype=torch.float64, kv_invalid_frac=0.2)
    scene = {n: _dev(t) for n, t in scene.items()}
    args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"])
    fast = kk.KnarpeAttention(32, 2, backend="triton").double().to(DEVICE)
    with pytest.raises(RuntimeError, match="float64 runs only through the interpreter"):
        fast(*args, 3, kv_invalid=scene["kv_invalid"])
    auto = kk.KnarpeAttention(32, 2, backend="auto").double().to(DEVICE)
    auto.load_state_dict(fast.state_dict())
    ref = kk.KnarpeAttention(32, 2, backend="reference").double().to(DEVICE)
    ref.load_state_dict(fast.state_dict())
    assert torch.equal(auto(*args, 3, kv_invalid=scene["kv_invalid"]), ref(*args, 3, kv_invalid=scene["kv_invalid"]))


def test_dispatch_allows_triton_with_grad():
    q = torch.randn(1, 2, 32, device=DEVICE, requires_grad=True)
    choice = kk.explain_backend(q, d_model=32, n_head=2, backend="triton", needs_grad=True)
    assert choice.chosen == "triton"


@pytest.mark.parametrize("layer_node", [True, False], ids=["layer_node", "autograd_layer"])
@pytest.mark.parametrize("G", [None, 6], ids=["G1-3d", "G6"])
def test_backward_takes_each_packed_weight_apart_once(G, layer_node, monkeypatch):
    """Training calls split the packed weights (in_proj q / kv rows, the relative-pose weight's
    key / value rows and its channel reorder) once each: a slice per block would cost a zero fill
    and a copy each in the backward (``slice_backward``, as would ``select_backward`` for the 3-D
    call's output), plus a sum per weight. Through autograd (LAYER_NODE off) only ``rpe_bias``'s
    value rows are sliced; the layer node (KnarpeLayer) writes every gradient whole."""
    from torch.utils._python_dispatch import TorchDispatchMode

    monkeypatch.setattr(attention_fwd, "LAYER_NODE", layer_node)
    seed = fresh_seed()
    scene = make_scene(seed, B=1, M=5, N=9, D=32, G=G, dtype=torch.float32)
    module = kk.KnarpeAttention(32, 2, backend="triton").train().to(DEVICE)
    q = scene["q"].to(DEVICE).requires_grad_()
    ops = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            ops.append(func.__name__.split(".")[0])
            return func(*args, **(kwargs or {}))

    out = module(q, scene["kv"].to(DEVICE), scene["q_pose"].to(DEVICE), scene["kv_pose"].to(DEVICE), 4)
    loss = out.float().square().sum()
    with Record():
        loss.backward()
    assert ops.count("slice_backward") == (0 if layer_node else 1) and "select_backward" not in ops, \
        (seed, sorted(set(ops)))
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in module.parameters()), seed


@pytest.mark.parametrize("p", [0.0, 0.25], ids=["no_dropout", "dropout"])
@pytest.mark.parametrize("G", [None, 3], ids=["G1", "G3"])
def test_eager_training_paths_give_the_same_gradients(G, p, monkeypatch):
    """An eager call that autograd tracks runs the whole layer as one node, KnarpeLayer (host
    time, perf-notes session 40); with LAYER_NODE off, the projections and the output GEMM run
    through autograd around KnarpeCoreValue (memory, session 39); outside eager (what
    torch.compile traces), torch.ops.knarpe.attention_core's registered autograd. All three
    compute the same outputs and gradients (the same dropout mask for the same seed)."""
    seed = fresh_seed()
    scene = make_scene(seed, B=2, M=5, N=11, D=32, G=G, dtype=torch.float32, kv_invalid_frac=0.2,
                       q_invalid_frac=0.2)
    module = kk.KnarpeAttention(32, 2, backend="triton", dropout=p).train().to(DEVICE)
    from knarpe_kernels.triton import attention_layer

    calls = {"layer": 0, "core_value": 0}
    for name, owner in (("layer", attention_layer.KnarpeLayer), ("core_value", attention_bwd.KnarpeCoreValue)):
        real_apply = owner.apply
        monkeypatch.setattr(owner, "apply", lambda *a, _real=real_apply, _name=name, **k:
                            calls.__setitem__(_name, calls[_name] + 1) or _real(*a, **k))

    def grads():
        q = scene["q"].to(DEVICE).requires_grad_()
        kv = scene["kv"].to(DEVICE).requires_grad_()
        module.zero_grad(set_to_none=True)
        torch.manual_seed(seed)  # the dropout seed tensor is drawn from it
        out = module(q, kv, scene["q_pose"].to(DEVICE), scene["kv_pose"].to(DEVICE), 4,
                     kv_invalid=scene["kv_invalid"].to(DEVICE), q_invalid=scene["q_invalid"].to(DEVICE))
        _weighted_loss([out], seed).backward()
        return [out.detach(), q.grad, kv.grad] + [p.grad for p in module.parameters()]

    layer = grads()
    assert calls == {"layer": 1, "core_value": 0}, seed
    monkeypatch.setattr(attention_fwd, "LAYER_NODE", False)
    autograd_layer = grads()
    assert calls == {"layer": 1, "core_value": 1}, seed
    monkeypatch.setattr(attention_fwd, "_eager_plain", lambda *tensors: False)
    registered = grads()
    assert calls == {"layer": 1, "core_value": 1}, seed  # through torch.ops.knarpe
    for name, a, b, c in zip(["out", "q", "kv"] + [n for n, _ in module.named_parameters()], layer, autograd_layer,
                             registered):
        assert torch.isfinite(a).all(), (name, seed)
        assert rel_err(a, c) <= 1e-6 and rel_err(b, c) <= 1e-6, (name, rel_err(a, c), rel_err(b, c), seed)
