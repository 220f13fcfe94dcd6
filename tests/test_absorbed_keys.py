"""v33's absorbed key / value projections (knarpe_kernels/triton/absorbed.py) against the float64
reference, through the Triton interpreter.

Every case checks that the call did take the absorbed path (a spy on ``absorbed_attention``),
so a rule change cannot turn these into tests of the standard path. Kernel outputs start as NaN
(POISON_OUTPUTS); padded key rows hold NaN, which the path must never read.
"""

from __future__ import annotations

import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest
import torch

pytest.importorskip("triton")

import knarpe_kernels as kk  # noqa: E402
from knarpe_kernels.triton import absorbed, attention_fwd  # noqa: E402

from helpers import assert_layer_output, fresh_seed, make_scene, reference_and_fast, rel_err  # noqa: E402

TOL = {torch.float64: 1e-12, torch.float32: 1e-5, torch.float16: 1e-2, torch.bfloat16: 1e-2}
ON_CPU_INTERPRETER = os.environ.get("TRITON_INTERPRET") == "1"
if not ON_CPU_INTERPRETER and not torch.cuda.is_available():
    pytest.skip("needs TRITON_INTERPRET=1 (CPU) or a CUDA device", allow_module_level=True)
DEVICE = "cpu" if ON_CPU_INTERPRETER else "cuda"  # gpu_check's gputests phase runs this file on the card
fp64_kernels = pytest.mark.skipif(not ON_CPU_INTERPRETER, reason="float64 kernels: interpreter only (CPU, CI)")


@pytest.fixture(autouse=True)
def absorbed_on(monkeypatch):
    monkeypatch.setattr(attention_fwd, "POISON_OUTPUTS", True)
    monkeypatch.setattr(absorbed, "ABSORBED_KEYS", True)


@pytest.fixture
def spy(monkeypatch):
    """calls["n"]: how many calls took the absorbed path."""
    calls = {"n": 0}
    real = absorbed.absorbed_attention

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(absorbed, "absorbed_attention", counting)
    return calls


def _modules(D, H, d_rpe, bias, dtype, seed):
    return reference_and_fast(seed, D, H, d_rpe, bias, dtype, DEVICE)


def _scene(seed, **kwargs):
    return make_scene(seed, device=DEVICE, **kwargs)


CASES = [
    # id, kwargs (2 M G H <= N in each)
    ("base", dict()),
    ("k1", dict(k=1)),
    ("k11_odd_N61", dict(N=61, k=11)),
    ("k_gt_valid_keys", dict(N=12, M=2, k=9, kv_invalid_frac=0.5)),
    ("B1_M1", dict(B=1, M=1)),
    ("B3", dict(B=3, M=4, N=40)),
    ("G3", dict(G=3, M=2, N=30, k=9)),
    ("H4_dh16", dict(D=64, H=4, M=2, N=24)),
    ("H1_G2", dict(D=32, H=1, G=2, M=3, N=23)),
    ("H3_nonpow2_D", dict(D=48, H=3, M=2, N=23)),
    ("drpe24_nonpow2", dict(d_rpe=24)),
    ("nobias", dict(bias=False)),
    ("kv_invalid_nan_rows", dict(kv_invalid_frac=0.4)),
    ("q_invalid", dict(q_invalid_frac=0.4)),
    ("limit_tensor", dict(dist_limit="tensor")),
    ("limit_tiny_all_empty", dict(dist_limit=1e-3)),
    ("all_masks_G2", dict(G=2, M=3, N=30, kv_invalid_frac=0.3, q_invalid_frac=0.3, dist_limit="tensor", k=8)),
]


def _run(spy, case_id, *, B=2, M=3, N=23, D=32, H=2, G=None, k=7, d_rpe=16, dtype=torch.float32, bias=True,
         kv_invalid_frac=0.0, q_invalid_frac=0.0, dist_limit=None, autocast=None, given_knn=False):
    seed = fresh_seed()
    msg = f"[{case_id} seed={seed}]"
    scene = _scene(seed, B=B, M=M, N=N, D=D, G=G, dtype=torch.float64, kv_invalid_frac=kv_invalid_frac,
                   q_invalid_frac=q_invalid_frac)
    ref, fast = _modules(D, H, d_rpe, bias, torch.float32 if autocast else dtype, seed)
    q = scene["q"].to(torch.float32 if autocast else dtype)
    kv = scene["kv"].to(q.dtype)
    if scene["kv_invalid"] is not None:
        kv[scene["kv_invalid"]] = float("nan")  # padding may hold anything; it must never be read
    kv_before = kv.clone()
    if dist_limit == "tensor":
        dist_limit = (torch.rand(B, M, generator=torch.Generator().manual_seed(seed)) * 12.0).to(DEVICE)
    knn_ref = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                            dist_limit=dist_limit, backend="reference")
    with torch.no_grad():
        expect = ref(q.double(), torch.nan_to_num(kv.double()), scene["q_pose"], scene["kv_pose"], knn=knn_ref,
                     q_invalid=scene["q_invalid"])
        with torch.autocast(DEVICE, dtype=autocast or torch.bfloat16, enabled=autocast is not None):
            if given_knn:
                out = fast(q, kv, scene["q_pose"], scene["kv_pose"], knn=knn_ref, q_invalid=scene["q_invalid"])
            else:
                out, (idx, masked) = fast(q, kv, scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                          q_invalid=scene["q_invalid"], dist_limit=dist_limit, return_knn=True)
                n_ok = ~knn_ref[1]
                assert torch.equal(idx[n_ok], knn_ref[0][n_ok]), msg
    assert spy["n"] == 1, f"{msg} the call did not take the absorbed path"
    want = autocast or dtype
    assert_layer_output(out, expect, want, q.shape, TOL[want], knn_ref[1], scene["q_invalid"], msg)
    assert torch.equal(torch.nan_to_num(kv, 7.0), torch.nan_to_num(kv_before, 7.0)), f"{msg} the keys were written"
    return kv


@pytest.mark.parametrize("case_id,kwargs", CASES, ids=[c[0] for c in CASES])
def test_absorbed_fp32_sweep(spy, case_id, kwargs):
    _run(spy, case_id, **kwargs)


@pytest.mark.parametrize("dtype", [pytest.param(torch.float64, marks=fp64_kernels), torch.bfloat16, torch.float16],
                         ids=["fp64", "bf16", "fp16"])
@pytest.mark.parametrize("G", [None, 2], ids=["G1", "G2"])
def test_absorbed_dtypes(spy, dtype, G):
    _run(spy, f"{dtype}-G{G}", dtype=dtype, G=G, M=2, kv_invalid_frac=0.3)


@pytest.mark.parametrize("autocast", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
def test_absorbed_under_autocast_reads_fp32_keys_in_place(spy, autocast, monkeypatch):
    """fp32 key tokens under autocast: the kernel gets the caller's tensor itself (no host cast,
    no zeroed copy; it rounds the rows it loads), and the result is within the 16-bit bound."""
    seen = []
    real = attention_fwd.attention_core_forward

    def watching(q_scaled, qhat, kv_proj, *args, **kwargs):
        seen.append((kv_proj.dtype, kv_proj.data_ptr(), q_scaled.dtype, kwargs.get("shared_kv")))
        return real(q_scaled, qhat, kv_proj, *args, **kwargs)

    monkeypatch.setattr(attention_fwd, "attention_core_forward", watching)
    kv = _run(spy, f"autocast-{autocast}", autocast=autocast, N=30, kv_invalid_frac=0.3)
    assert seen == [(torch.float32, kv.data_ptr(), autocast, True)], seen


def test_absorbed_with_a_given_selection(spy):
    _run(spy, "given_knn", given_knn=True)


@pytest.mark.parametrize("G", [None, 2], ids=["G1", "G2"])
def test_absorbed_dropout_draws_the_standard_paths_mask(spy, G, monkeypatch):
    """p > 0 (a module in training mode, no grad): the same seed gives the standard path's
    output, the kernels' own dropout mask included (rows (g, h) keep their Philox offsets)."""
    seed = fresh_seed()
    scene = _scene(seed, B=2, M=2, N=25, D=32, G=G, dtype=torch.float32, kv_invalid_frac=0.2)
    _, fast = _modules(32, 2, 16, True, torch.float32, seed)
    fast.dropout = 0.5
    fast.train()
    args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], 9)
    with torch.no_grad():
        torch.manual_seed(seed)
        out = fast(*args, kv_invalid=scene["kv_invalid"])
        assert spy["n"] == 1
        monkeypatch.setattr(absorbed, "ABSORBED_KEYS", False)
        torch.manual_seed(seed)
        expect = fast(*args, kv_invalid=scene["kv_invalid"])
    assert spy["n"] == 1
    assert (out == 0).float().mean() < 0.9, "everything dropped"
    err = rel_err(out, expect)
    assert err <= 1e-5, f"[seed={seed}] rel err {err:.2e} against the standard path with dropout"


@pytest.mark.skipif(ON_CPU_INTERPRETER, reason="HPTR's width (D = d_rpe = 256): CUDA only (slow in the interpreter)")
@pytest.mark.parametrize("autocast", [None, torch.bfloat16], ids=["fp32", "bf16-autocast"])
@pytest.mark.parametrize("M,N,k", [(40, 1024, 72), (64, 1064, 144)], ids=["enhance-TL", "enhance-agent"])
def test_absorbed_at_hptr_shapes_on_cuda(spy, autocast, M, N, k):
    _run(spy, f"cuda-{M}x{N}", B=1, M=M, N=N, D=256, H=4, k=k, d_rpe=256, autocast=autocast, kv_invalid_frac=0.1)


def _why(q, kv, *, knn=None, kv_invalid=None, H=2, weights=None, fuse=False):
    weights = weights if weights is not None else (torch.zeros(3, 3, device=DEVICE),)
    return absorbed.why_not_absorbed(q, kv, knn, kv_invalid, H, weights, fuse)


def test_which_calls_take_the_absorbed_path(monkeypatch):
    def randn(*shape):
        return torch.randn(*shape, device=DEVICE)

    q, kv = randn(1, 4, 32), randn(1, 40, 32)
    assert _why(q, kv) is None
    assert "self-attention" in _why(kv, kv)
    assert "2 M G H = 64 > N = 40" in _why(randn(1, 4, 4, 32), kv)
    assert "one-launch selection" in _why(q, kv, fuse=True)
    assert "knn= with kv_invalid" in _why(q, kv, knn=(torch.zeros(1, 4, 3, dtype=torch.long, device=DEVICE),) * 2,
                                          kv_invalid=torch.zeros(1, 40, dtype=torch.bool, device=DEVICE))
    assert "width 512" in _why(randn(1, 2, 512), randn(1, 40, 512))
    assert "G H = 1" in _why(q, kv, H=1)
    assert "float64 for torch.float32" in _why(q, kv.double())
    assert "a device the kernels do not run on" in _why(torch.randn(1, 4, 32, device="meta"),
                                                        torch.randn(1, 40, 32, device="meta"))
    w = torch.zeros(3, 3, requires_grad=True, device=DEVICE)
    assert _why(q, kv, weights=(w,)) is None  # training calls take it too
    monkeypatch.setattr(absorbed, "ABSORBED_KEYS", False)
    assert "off" in _why(q, kv)


GRAD_TOL = {torch.float64: 1e-10, torch.float32: 1e-4, torch.bfloat16: 2e-2}
GRAD_CASES = [
    # id, kwargs (2 M G H <= N in each)
    ("base", dict()),
    ("G2_k9", dict(G=2, M=2, N=30, k=9)),
    ("H4_dh16_nobias", dict(D=64, H=4, M=2, N=24, bias=False)),
    ("masks", dict(M=4, N=30, kv_invalid_frac=0.3, q_invalid_frac=0.3, dist_limit=6.0)),
]


def _train(spy, case_id, *, B=2, M=3, N=23, D=32, H=2, G=None, k=7, d_rpe=16, dtype=torch.float32, bias=True,
           kv_invalid_frac=0.0, q_invalid_frac=0.0, dist_limit=None, autocast=None):
    """out and the gradients of (out * w).sum() w.r.t. q, kv and every parameter, triton (absorbed)
    against the float64 reference on the same inputs."""
    seed = fresh_seed()
    msg = f"[{case_id} seed={seed}]"
    scene = _scene(seed, B=B, M=M, N=N, D=D, G=G, dtype=torch.float64, kv_invalid_frac=kv_invalid_frac,
                   q_invalid_frac=q_invalid_frac)
    ref, fast = _modules(D, H, d_rpe, bias, dtype, seed)
    masks = dict(kv_invalid=scene["kv_invalid"], q_invalid=scene["q_invalid"], dist_limit=dist_limit)
    w = torch.randn(scene["q"].shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(DEVICE)

    def grads(module, dt, cast):
        q = scene["q"].to(dt).requires_grad_()
        kv = scene["kv"].to(dt).requires_grad_()
        with torch.autocast(DEVICE, dtype=cast or torch.bfloat16, enabled=cast is not None):
            out = module(q, kv, scene["q_pose"], scene["kv_pose"], k, **masks)
        (out.double() * w).sum().backward()
        return [out, q.grad, kv.grad] + [p.grad for p in module.parameters()]

    got = grads(fast, dtype, autocast)
    assert spy["n"] == 1, f"{msg} the training call did not take the absorbed path"
    want = grads(ref, torch.float64, None)
    names = ["out", "dq", "dkv"] + [n for n, _ in fast.named_parameters()]
    bound = GRAD_TOL[autocast or dtype]
    for name, a, b in zip(names, got, want):
        err = rel_err(a, b)
        assert err <= bound, f"{msg} {name}: rel err {err:.2e} > {bound:.0e}"
    if scene["kv_invalid"] is not None:  # padded keys are never chosen: exactly zero gradient
        assert torch.all(got[2][scene["kv_invalid"]] == 0), msg


@pytest.mark.parametrize("autocast", [None, torch.bfloat16], ids=["fp32", "bf16-autocast"])
@pytest.mark.parametrize("case_id,kwargs", GRAD_CASES, ids=[c[0] for c in GRAD_CASES])
def test_absorbed_training_gradients_match_the_reference(spy, case_id, kwargs, autocast):
    _train(spy, case_id, autocast=autocast, **kwargs)


@fp64_kernels
def test_absorbed_gradcheck_fp64(spy):
    """torch.autograd.gradcheck of the layer on the absorbed path (float64, tiny)."""
    seed = fresh_seed()
    scene = _scene(seed, B=1, M=2, N=11, D=32, dtype=torch.float64, kv_invalid_frac=0.2)
    _, fast = _modules(32, 2, 16, True, torch.float64, seed)
    q = scene["q"].clone().requires_grad_()
    kv = scene["kv"].clone().requires_grad_()

    def f(q, kv):
        return fast(q, kv, scene["q_pose"], scene["kv_pose"], 5, kv_invalid=scene["kv_invalid"])

    assert torch.autograd.gradcheck(f, (q, kv), eps=1e-6, atol=1e-7, fast_mode=True), f"[seed={seed}]"
    assert spy["n"] > 0


@pytest.mark.parametrize("G", [None, 2], ids=["G1", "G2"])
def test_absorbed_training_dropout_equals_the_standard_path(spy, G, monkeypatch):
    """p > 0 in training: the same seed gives the standard path's output and gradients (the
    forward's mask regenerated by the backward on both paths)."""
    seed = fresh_seed()
    scene = _scene(seed, B=2, M=2, N=25, D=32, G=G, dtype=torch.float32, kv_invalid_frac=0.2)
    _, fast = _modules(32, 2, 16, True, torch.float32, seed)
    fast.dropout = 0.5
    fast.train()

    def run():
        fast.zero_grad()
        q, kv = scene["q"].clone().requires_grad_(), scene["kv"].clone().requires_grad_()
        torch.manual_seed(seed)
        out = fast(q, kv, scene["q_pose"], scene["kv_pose"], 9, kv_invalid=scene["kv_invalid"])
        (out * torch.linspace(-1, 1, out.numel(), device=DEVICE).view_as(out)).sum().backward()
        return [out, q.grad, kv.grad] + [p.grad.clone() for p in fast.parameters()]

    got = run()
    assert spy["n"] == 1
    monkeypatch.setattr(absorbed, "ABSORBED_KEYS", False)
    want = run()
    assert spy["n"] == 1
    assert (got[0] == 0).float().mean() < 0.9, "everything dropped"
    for i, (a, b) in enumerate(zip(got, want)):
        err = rel_err(a, b)
        assert err <= 1e-4, f"[seed={seed}] tensor {i}: rel err {err:.2e} against the standard path"


def test_absorbed_deterministic_backward_is_repeatable_and_agrees_with_atomics(spy):
    seed = fresh_seed()
    scene = _scene(seed, B=2, M=3, N=23, D=32, dtype=torch.float32, kv_invalid_frac=0.2)
    _, fast = _modules(32, 2, 16, True, torch.float32, seed)

    def kv_grad(deterministic):
        kv = scene["kv"].clone().requires_grad_()
        torch.use_deterministic_algorithms(deterministic, warn_only=True)
        try:
            out = fast(scene["q"], kv, scene["q_pose"], scene["kv_pose"], 7, kv_invalid=scene["kv_invalid"])
            out.square().sum().backward()
        finally:
            torch.use_deterministic_algorithms(False)
        return kv.grad

    first, second, atomic = kv_grad(True), kv_grad(True), kv_grad(False)
    assert spy["n"] == 3
    assert torch.equal(first, second), f"[seed={seed}] two deterministic backwards differ"
    assert rel_err(first, atomic) <= 1e-6, f"[seed={seed}]"


def test_absorbed_refuses_double_backward(spy):
    seed = fresh_seed()
    scene = _scene(seed, B=1, M=2, N=23, D=32, dtype=torch.float32)
    _, fast = _modules(32, 2, 16, True, torch.float32, seed)
    q = scene["q"].clone().requires_grad_()
    out = fast(q, scene["kv"], scene["q_pose"], scene["kv_pose"], 7)
    (g,) = torch.autograd.grad(out.sum(), q, create_graph=True)
    with pytest.raises(RuntimeError, match="(?i)double backward|once_differentiable|twice"):
        g.sum().backward()


def test_hptr_enhance_layers_take_the_absorbed_path(spy):
    """The model's light and agent cross-attention layers (few queries over the map) take the path
    in inference, and its predictions equal the reference backend's."""
    from test_hptr_model import make_inputs, small_model

    seed = fresh_seed()
    model = small_model(seed, backend="triton").to(DEVICE)
    ref = small_model(seed, backend="reference").to(DEVICE)
    ref.load_state_dict(model.state_dict())
    inputs = {n: t.to(DEVICE) for n, t in make_inputs(seed, A=3, NT=2).items()}
    with torch.no_grad():
        valid, conf, pred = model(**inputs)
        assert spy["n"] == 4, f"[seed={seed}] {spy['n']} calls took the absorbed path, not the 4 cross layers"
        valid_ref, conf_ref, pred_ref = ref(**inputs)
    assert torch.equal(valid, valid_ref)
    for got, want in ((conf, conf_ref), (pred, pred_ref)):
        err = rel_err(got, want)
        assert err <= 1e-4, f"[seed={seed}] rel err {err:.2e} against the reference backend"
