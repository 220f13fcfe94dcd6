"""The ``knarpe`` torch.library ops (knarpe_kernels/ops.py) and what they enable: torch.compile
(fullgraph, dynamic shapes without recompiles), torch.export, autocast, deterministic backward,
dispatch, opcheck of the ops' schemas / fake impls / autograd, and the import-time promises.

On CPU the Triton variants run through the interpreter (TRITON_INTERPRET=1, set here before
triton is imported) at tiny shapes; the reference variants need nothing. CUDA-only tests (real
kernels, Inductor, CUDA graphs) are at the end and skip without a GPU.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

import knarpe_kernels as kk  # noqa: E402
from knarpe_kernels import dispatch, ops, reference  # noqa: E402

from helpers import fresh_seed, generator, rel_err  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HAVE_TRITON = dispatch.triton_available() is None
INTERPRETER = os.environ.get("TRITON_INTERPRET") == "1"
CUDA = torch.cuda.is_available()
needs_interpreter = pytest.mark.skipif(not (HAVE_TRITON and INTERPRETER),
                                       reason="needs triton and TRITON_INTERPRET=1")
needs_cuda = pytest.mark.skipif(not (CUDA and HAVE_TRITON), reason="needs a CUDA device and triton")
BACKENDS = ["reference", pytest.param("triton", marks=needs_interpreter)]


@pytest.fixture(autouse=True)
def fresh_dynamo():
    """Every test compiles new module instances of one class, and Dynamo's recompile limit is
    per code object (KnarpeAttention.forward): start each test from an empty cache."""
    yield
    if "torch._dynamo" in sys.modules:
        torch._dynamo.reset()


def core_inputs(seed, B=2, M=4, N=9, G=2, D=32, H=2, d_rpe=16, k=5, dtype=torch.float64, requires_grad=True):
    g = generator(seed)
    qs = torch.randn(B, M, G, D, generator=g, dtype=torch.float64).to(dtype)
    qh = (0.3 * torch.randn(B, M, G, H, d_rpe, generator=g, dtype=torch.float64)).to(dtype)
    kvp = torch.randn(B, N, 2 * D, generator=g, dtype=torch.float64).to(dtype)
    pose_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    qp = (torch.randn(B, M, 3, generator=g, dtype=torch.float64) * 3).to(pose_dtype)
    kp = (torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 3).to(pose_dtype)
    kv_invalid = torch.rand(B, N, generator=g) < 0.2
    idx, masked = reference.knn_select(qp, kp, k, kv_invalid=kv_invalid)
    masked = masked.clone()
    masked[0, 0] = True  # a query with no neighbour
    if requires_grad:
        qs, qh, kvp = (t.requires_grad_() for t in (qs, qh, kvp))
    return qs, qh, kvp, qp, kp, idx, masked


def seed_tensor(value=0):
    return torch.tensor([value], dtype=torch.int64)


# --------------------------------------------------------------------------------------------
# registration and import-time promises
# --------------------------------------------------------------------------------------------
def test_ops_are_registered_with_schemas():
    schemas = {name: str(getattr(torch.ops.knarpe, name).default._schema)
               for name in ("knn_select", "attention_core", "attention_core_backward")}
    assert "knarpe::knn_select(Tensor q_pose, Tensor kv_pose, SymInt k, Tensor? kv_invalid" in schemas["knn_select"]
    assert "-> (Tensor, Tensor)" in schemas["knn_select"]
    assert "Tensor idx, Tensor masked, float dropout_p, Tensor seed, bool? deterministic=None" \
        in schemas["attention_core"]
    assert schemas["attention_core"].endswith("-> (Tensor, Tensor, Tensor, Tensor)")
    assert schemas["attention_core_backward"].endswith("-> (Tensor, Tensor, Tensor)")


def test_import_touches_neither_cuda_nor_triton():
    code = ("import sys, torch, knarpe_kernels, knarpe_kernels.ops; "
            "assert hasattr(torch.ops.knarpe, 'attention_core'); "
            "assert 'triton' not in sys.modules, 'triton imported'; "
            "assert 'torch._dynamo' not in sys.modules, 'torch._dynamo imported (it imports triton)'; "
            "assert not torch.cuda.is_initialized(), 'CUDA initialised'")
    env = {k: v for k, v in os.environ.items() if k not in ("KNARPE_LOG", "TRITON_INTERPRET")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    r = subprocess.run([sys.executable, "-c", code], cwd=str(REPO), env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]


# --------------------------------------------------------------------------------------------
# the reference core against the Triton core (interpreter), and its written-out backward
# --------------------------------------------------------------------------------------------
@needs_interpreter
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["fp64", "fp32"])
def test_reference_core_matches_triton_core(dtype):
    from knarpe_kernels.triton import attention_bwd, attention_fwd

    seed = fresh_seed()
    qs, qh, kvp, qp, kp, idx, masked = core_inputs(seed, dtype=dtype, requires_grad=False)
    want = attention_fwd.attention_core_forward(qs, qh, kvp, qp, kp, idx.shape[2], knn=(idx, masked))[:4]
    got = reference.attention_core(qs, qh, kvp, qp, kp, idx, masked)
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    for name, a, b in zip(("z", "sigma", "lse", "kept"), got, want):
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert torch.equal(torch.isinf(a), torch.isinf(b)), name
        fa, fb = torch.where(torch.isinf(a), 0.0, a), torch.where(torch.isinf(b), 0.0, b)
        assert rel_err(fa, fb) <= tol, f"{name}: {rel_err(fa, fb):.2e} (seed {seed})"
    # backward: the reference's written-out gradients against the fused backward
    g = generator(seed + 1)
    grads = [torch.randn(t.shape, generator=g, dtype=torch.float64).to(t.dtype) for t in want]
    grads[2] = torch.where(torch.isinf(want[2]), 0.0, grads[2])
    z, sigma, lse, kept = want
    w = attention_bwd.attention_core_backward(qs, qh, kvp, qp, kp, idx, masked, lse, z, sigma, kept, *grads)
    r = reference.attention_core_backward(qs, qh, kvp, qp, kp, idx, masked, lse, z, sigma, kept, *grads)
    for name, a, b in zip(("dq", "dqhat", "dkv"), r, w):
        assert a.dtype == b.dtype and rel_err(a, b) <= 10 * tol, f"{name}: {rel_err(a, b):.2e} (seed {seed})"


@pytest.mark.parametrize("dropout", [0.0, 0.4], ids=["no_dropout", "dropout"])
def test_reference_backward_is_autograd_of_reference_forward(dropout):
    seed = fresh_seed()
    qs, qh, kvp, qp, kp, idx, masked = core_inputs(seed)
    s = seed_tensor(seed % 2**31)
    outs = reference.attention_core(qs, qh, kvp, qp, kp, idx, masked, dropout_p=dropout, seed=s)
    g = generator(seed + 1)
    grads = [torch.randn(t.shape, generator=g, dtype=t.dtype) for t in outs]
    grads[2] = torch.where(torch.isinf(outs[2]), 0.0, grads[2])
    want = torch.autograd.grad([o for o in outs], [qs, qh, kvp], grads)
    got = reference.attention_core_backward(qs.detach(), qh.detach(), kvp.detach(), qp, kp, idx, masked,
                                            *(o.detach() for o in (outs[2], outs[0], outs[1], outs[3])),
                                            grads[0], grads[1], grads[2], grads[3], dropout_p=dropout,
                                            seed=s if dropout else None)
    for name, a, b in zip(("dq", "dqhat", "dkv"), got, want):
        assert rel_err(a, b) <= 1e-10, f"{name}: {rel_err(a, b):.2e} (seed {seed})"


@pytest.mark.parametrize("d_rpe", [8, 16, 48])
def test_internal_order_by_views_is_the_kernels_permutation(d_rpe):
    from knarpe_kernels.encoding import pose_encoding

    rel = torch.randn(4, 3, dtype=torch.float64)
    pub = pose_encoding(rel, d_rpe)
    perm = torch.tensor(_internal_rpe_order_list(d_rpe))
    assert torch.equal(reference.to_internal_rpe_order(pub), pub[:, perm])


def _internal_rpe_order_list(d_rpe):
    n8, n4 = d_rpe // 8, d_rpe // 4
    perm = []
    for u in range(d_rpe // 2):
        if u < n8:
            perm += [u, n8 + u]
        elif u < n4:
            perm += [n4 + u - n8, n4 + n8 + u - n8]
        else:
            perm += [2 * n4 + u - n4, 3 * n4 + u - n4]
    return perm


@needs_interpreter
def test_kernels_read_the_seed_tensor():
    """A seed tensor and the same int draw the same Philox mask (forward and backward)."""
    from knarpe_kernels.triton import attention_bwd, attention_fwd

    seed = fresh_seed()
    qs, qh, kvp, qp, kp, idx, masked = core_inputs(seed, dtype=torch.float32, requires_grad=False)
    s = seed % 2**31
    a = attention_fwd.attention_core_forward(qs, qh, kvp, qp, kp, idx.shape[2], knn=(idx, masked), dropout_p=0.4,
                                             seed=s)[:4]
    b = attention_fwd.attention_core_forward(qs, qh, kvp, qp, kp, idx.shape[2], knn=(idx, masked), dropout_p=0.4,
                                             seed=seed_tensor(s))[:4]
    c = attention_fwd.attention_core_forward(qs, qh, kvp, qp, kp, idx.shape[2], knn=(idx, masked), dropout_p=0.4,
                                             seed=seed_tensor(s + 1))[:4]
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and not torch.equal(a[3], c[3])
    grads = [torch.ones_like(a[0]), torch.ones_like(a[1]), None, torch.ones_like(a[3])]
    ga = attention_bwd.attention_core_backward(qs, qh, kvp, qp, kp, idx, masked, a[2], a[0], a[1], a[3], *grads,
                                               dropout_p=0.4, seed=s)
    gb = attention_bwd.attention_core_backward(qs, qh, kvp, qp, kp, idx, masked, a[2], a[0], a[1], a[3], *grads,
                                               dropout_p=0.4, seed=seed_tensor(s))
    assert all(torch.equal(x, y) for x, y in zip(ga, gb))


# --------------------------------------------------------------------------------------------
# opcheck: schema, fake impl, autograd registration, AOT dispatch (static and dynamic)
# --------------------------------------------------------------------------------------------
OPCHECK_VARIANTS = ["reference", pytest.param("triton", marks=needs_interpreter)]


@pytest.mark.parametrize("variant", OPCHECK_VARIANTS)
def test_opcheck_knn_select(variant, monkeypatch):
    if variant == "reference":
        monkeypatch.setattr(ops, "kernels_run_on", lambda t: False)
    g = generator(fresh_seed())
    qp, kp = torch.randn(2, 5, 3, generator=g), torch.randn(2, 7, 3, generator=g)
    inv = torch.rand(2, 7, generator=g) < 0.3
    lim = torch.rand(2, 5, generator=g) * 2
    for args in ((qp, kp, 3, None, None, None), (qp, kp, 4, inv, lim, None), (qp, kp, 9, inv, None, 1.5)):
        torch.library.opcheck(torch.ops.knarpe.knn_select.default, args)


@pytest.mark.parametrize("variant", OPCHECK_VARIANTS)
@pytest.mark.parametrize("dropout", [0.0, 0.3], ids=["no_dropout", "dropout"])
def test_opcheck_attention_core(variant, dropout, monkeypatch):
    if variant == "reference":
        monkeypatch.setattr(ops, "kernels_run_on", lambda t: False)
    seed = fresh_seed()
    qs, qh, kvp, qp, kp, idx, masked = core_inputs(seed, B=1, M=3, N=6, G=2, D=16, H=1, d_rpe=16, k=4,
                                                   dtype=torch.float32)
    args = (qs, qh, kvp, qp, kp, idx, masked, dropout, seed_tensor(seed % 2**31), None)
    torch.library.opcheck(torch.ops.knarpe.attention_core.default, args)
    with torch.no_grad():
        z, sigma, lse, kept = torch.ops.knarpe.attention_core(*args)
    bargs = (qs.detach(), qh.detach(), kvp.detach(), qp, kp, idx, masked, lse, z, sigma, kept,
             torch.ones_like(z), torch.ones_like(sigma), None, torch.ones_like(kept), dropout,
             seed_tensor(seed % 2**31), False)
    torch.library.opcheck(torch.ops.knarpe.attention_core_backward.default, bargs)


@pytest.mark.parametrize("device", [pytest.param("cpu", marks=needs_interpreter), pytest.param("cuda", marks=needs_cuda)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_backward_op_returns_no_aliases_when_lists_split(dtype, device, monkeypatch):
    """With its neighbour lists split (k > SPLIT_ALIGN = 32), the Triton backward returns dq,
    dq-hat and dkv as views of one buffer (one zero fill, one cast); the op must return three
    tensors of their own (a custom op's returns may not alias each other or an input:
    torch.compile refused the captured HPTR training step for it, session 48 on the H200), with
    the same values (to the atomics' summation order on CUDA)."""
    from knarpe_kernels.triton import attention_bwd

    monkeypatch.setattr(attention_bwd, "BACKWARD_SPLITS", 2)
    seed = fresh_seed()
    inputs = core_inputs(seed, B=1, M=3, N=45, G=1, D=16, H=2, d_rpe=16, k=40, dtype=dtype, requires_grad=False)
    qs, qh, kvp, qp, kp, idx, masked = (t.to(device) for t in inputs)
    seed_t = seed_tensor().to(device)
    with torch.no_grad():
        z, sigma, lse, kept = torch.ops.knarpe.attention_core(qs, qh, kvp, qp, kp, idx, masked, 0.0, seed_t, None)
    bargs = (qs, qh, kvp, qp, kp, idx, masked, lse, z, sigma, kept, torch.ones_like(z), torch.ones_like(sigma), None,
             torch.ones_like(kept), 0.0, seed_t, False)
    views = attention_bwd.attention_core_backward(*bargs[:15], dropout_p=0.0, seed=seed_t, deterministic=False)
    assert len({t.untyped_storage().data_ptr() for t in views}) == 1, "the split path no longer packs (test moot)"
    grads = torch.ops.knarpe.attention_core_backward(*bargs)
    storages = [t.untyped_storage().data_ptr() for t in grads]
    given = {t.untyped_storage().data_ptr() for t in bargs if isinstance(t, torch.Tensor)}
    assert len(set(storages)) == 3 and not given & set(storages), f"seed {seed}"
    for got, want in zip(grads, views):
        same = torch.equal(got, want) if device == "cpu" else rel_err(got, want) <= (1e-5 if dtype == torch.float32
                                                                                       else 1e-2)
        assert got.dtype == want.dtype and same, f"seed {seed}"
    torch.library.opcheck(torch.ops.knarpe.attention_core_backward.default, bargs)


@pytest.mark.parametrize("variant", OPCHECK_VARIANTS)
def test_gradcheck_attention_core_op_with_dropout(variant, monkeypatch):
    """Through the op's registered autograd, fp64: forward and backward draw one mask."""
    if variant == "reference":
        monkeypatch.setattr(ops, "kernels_run_on", lambda t: False)
    seed = fresh_seed()
    qs, qh, kvp, qp, kp, idx, masked = core_inputs(seed, B=1, M=3, N=6, G=2, D=16, H=1, d_rpe=16, k=4)
    s = seed_tensor(seed % 2**31)

    def f(a, b, c):
        outs = torch.ops.knarpe.attention_core(a, b, c, qp, kp, idx, masked, 0.4, s, None)
        return tuple(torch.where(torch.isinf(o), 0.0, o) for o in outs)

    assert torch.autograd.gradcheck(f, (qs, qh, kvp), fast_mode=True), f"seed {seed}"


def test_fake_impls_give_exact_shapes():
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode():
        qs, qh, kvp = torch.empty(2, 7, 3, 32), torch.empty(2, 7, 3, 2, 24), torch.empty(2, 11, 64)
        qp, kp = torch.empty(2, 7, 3), torch.empty(2, 11, 3)
        idx, masked = torch.ops.knarpe.knn_select(qp, kp, 5, None, None, 2.0)
        assert idx.shape == (2, 7, 5) and idx.dtype == torch.int64 and masked.dtype == torch.bool
        z, sigma, lse, kept = torch.ops.knarpe.attention_core(qs, qh, kvp, qp, kp, idx, masked, 0.0,
                                                              torch.empty(1, dtype=torch.int64), None)
        assert z.shape == (2, 7, 3, 32) and sigma.shape == (2, 7, 3, 2, 24)
        assert lse.shape == kept.shape == (2, 7, 3, 2) and z.dtype == torch.float32
        z64 = torch.ops.knarpe.attention_core(qs.double(), qh.double(), kvp.double(), qp, kp, idx, masked, 0.0,
                                              torch.empty(1, dtype=torch.int64), None)[0]
        assert z64.dtype == torch.float64


# --------------------------------------------------------------------------------------------
# torch.compile: fullgraph, dynamic shapes without recompiles, gradients
# --------------------------------------------------------------------------------------------
def _attn_scene(g, B=2, M=5, N=8, G=None, D=32):
    qshape = (B, M, D) if G is None else (B, M, G, D)
    return (torch.randn(*qshape, generator=g), torch.randn(B, N, D, generator=g),
            torch.randn(B, M, 3, generator=g) * 2, torch.randn(B, N, 3, generator=g) * 2)


def _counter(backend="aot_eager"):
    """A torch.compile backend that counts frames compiled (one per (re)compilation); with
    aot_eager the graphs go through AOTAutograd (fake impls, registered autograd, backward op)."""
    import torch._dynamo.testing

    return torch._dynamo.testing.CompileCounterWithBackend(backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_compile_knarpe_attention_fullgraph_dynamic_no_recompile(backend):
    seed = fresh_seed()
    g = generator(seed)
    torch.manual_seed(seed)
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend=backend)
    counter = _counter()
    compiled = torch.compile(attn, fullgraph=True, dynamic=True, backend=counter)
    sizes = [(5, 8), (7, 12), (3, 4), (9, 6)]
    first = None
    for M, N in sizes:
        q, kv, qp, kp = _attn_scene(g, M=M, N=N)
        inv = torch.rand(2, N, generator=g) < 0.2
        got, (idx, masked) = compiled(q, kv, qp, kp, 3, kv_invalid=inv, dist_limit=3.0, return_knn=True)
        first = counter.frame_count if first is None else first
        want, (widx, wmasked) = attn(q, kv, qp, kp, 3, kv_invalid=inv, dist_limit=3.0, return_knn=True)
        assert torch.equal(masked, wmasked) and torch.equal(idx[~masked], widx[~wmasked])
        assert rel_err(got, want) <= 1e-6, f"{backend} M={M} N={N}: {rel_err(got, want):.2e} (seed {seed})"
        # gradients through the compiled graph (the backward op for triton)
        grads = torch.autograd.grad(got.square().sum(), [attn.in_proj_weight, attn.mlp_rpe.weight])
        wgrads = torch.autograd.grad(want.square().sum(), [attn.in_proj_weight, attn.mlp_rpe.weight])
        for a, b in zip(grads, wgrads):
            assert rel_err(a, b) <= 1e-5, f"{backend} grad M={M} N={N}: {rel_err(a, b):.2e} (seed {seed})"
    # (the count after the first call may include an empty frame Dynamo compiles on the way in)
    assert counter.frame_count == first, f"{counter.frame_count - first} recompilations for {len(sizes)} sizes"
    assert sum(len(list(gm.graph.nodes)) > 2 for gm in counter.graphs) == 1, "more than one graph"
    names = {str(n.target) for gm in counter.graphs for n in gm.graph.nodes if n.op == "call_function"}
    if backend == "triton":
        assert "knarpe.attention_core" in names and "knarpe.knn_select" in names, names


@pytest.mark.parametrize("backend", ["auto"] + BACKENDS)
def test_compile_with_debug_logging_has_no_graph_break(backend):
    logger = logging.getLogger("knarpe_kernels")
    old = logger.level
    logger.setLevel(logging.DEBUG)
    try:
        g = generator(fresh_seed())
        attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend=backend).eval()
        q, kv, qp, kp = _attn_scene(g, G=3)
        with torch.no_grad():
            got = torch.compile(attn, fullgraph=True, backend="eager")(q, kv, qp, kp, 4)
            want = attn(q, kv, qp, kp, 4)
        assert rel_err(got, want) <= 1e-6
    finally:
        logger.setLevel(old)


@pytest.mark.parametrize("backend", BACKENDS)
def test_compile_dropout_seed_is_a_device_tensor(backend):
    """Training with dropout compiles fullgraph (no .item()); two calls draw different masks."""
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, dropout=0.5, backend=backend).train()
    q, kv, qp, kp = _attn_scene(g, M=6, N=10)
    compiled = torch.compile(attn, fullgraph=True, backend="aot_eager")
    a, b = compiled(q, kv, qp, kp, 6), compiled(q, kv, qp, kp, 6)
    assert a.shape == q.shape and not torch.equal(a, b)
    a.sum().backward()
    assert attn.in_proj_weight.grad is not None and torch.isfinite(attn.in_proj_weight.grad).all()


def _hptr(seed, backend):
    """The small test model with one layer per attention stack, random weights from ``seed``.
    Tracing time grows with the layer count, and one layer already traces each stack's code."""
    import hptr
    from test_hptr_model import SMALL

    layers = dict(n_intra_map_layers=1, n_enhance_tl_layers=1, n_enhance_agent_layers=1, n_anchor_layers=1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = hptr.HPTR(**{**SMALL, **layers, "backend": backend}).eval()
    assert all(m.backend == backend for m in model.modules() if isinstance(m, kk.KnarpeAttention))
    return model


def _hptr_inputs(seed, **kw):
    from test_hptr_model import make_inputs

    inputs = make_inputs(seed, **kw)
    keys = ("agent_valid", "agent_type", "agent_attr", "agent_pose", "map_valid", "map_attr", "map_pose",
            "tl_valid", "tl_attr", "tl_pose")
    return tuple(inputs[k] for k in keys)


@pytest.mark.parametrize("backend", BACKENDS)
def test_compile_hptr_fullgraph_dynamic_no_recompile(backend):
    seed = fresh_seed()
    model = _hptr(seed, backend)
    counter = _counter("eager")
    compiled = torch.compile(model, fullgraph=True, dynamic=True, backend=counter)
    first = None
    with torch.no_grad():
        # sizes above every k of the model: min(k, N) with N == k would guard on equality
        for i, (A, M) in enumerate([(6, 13), (7, 15), (9, 14)]):
            args = _hptr_inputs(seed + i, A=A, M=M)
            got, want = compiled(*args), model(*args)
            first = counter.frame_count if first is None else first
            assert torch.equal(got[0], want[0])
            for a, b in zip(got[1:], want[1:]):
                assert rel_err(a, b) <= 1e-5, f"{backend} A={A} M={M}: {rel_err(a, b):.2e} (seed {seed})"
    assert counter.frame_count == first, f"{counter.frame_count - first} recompilations"


def _no_cxx_compiler(exc: BaseException) -> bool:
    """Whether an exception (or one it was raised from) says Inductor found no working C++ compiler."""
    while exc is not None:
        if type(exc).__name__ in ("InvalidCxxCompiler", "CppCompileError") or isinstance(exc, FileNotFoundError):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


@pytest.mark.parametrize("backend", BACKENDS)
def test_compile_inductor_cpu(backend):
    """Inductor on CPU (needs a C++ compiler; skipped when it cannot build); the ops stay
    opaque nodes (fallback kernels) in Inductor's output."""
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend=backend).eval()
    q, kv, qp, kp = _attn_scene(g)
    try:
        with torch.no_grad():
            got = torch.compile(attn, fullgraph=True)(q, kv, qp, kp, 3)
    except Exception as exc:
        if not _no_cxx_compiler(exc):  # anything else is a failure of ours, not of the machine
            raise
        pytest.skip(f"inductor could not build on this machine: {type(exc).__name__}: {exc}")
    with torch.no_grad():
        want = attn(q, kv, qp, kp, 3)
    assert rel_err(got, want) <= 1e-5


# --------------------------------------------------------------------------------------------
# torch.export
# --------------------------------------------------------------------------------------------
def _op_names(ep):
    return {str(n.target) for n in ep.graph.nodes if n.op == "call_function"}


@pytest.mark.parametrize("backend", BACKENDS)
def test_export_knarpe_attention(backend):
    seed = fresh_seed()
    g = generator(seed)
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend=backend).eval()
    q, kv, qp, kp = _attn_scene(g, G=2)
    inv = torch.rand(2, 8, generator=g) < 0.2

    class Call(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.attn = attn

        def forward(self, q, kv, qp, kp, inv):
            return self.attn(q, kv, qp, kp, 4, kv_invalid=inv, dist_limit=2.5)

    M, N = torch.export.Dim("M", min=2), torch.export.Dim("N", min=5)  # N >= k: the reference selects min(k, N)
    ep = torch.export.export(Call(), (q, kv, qp, kp, inv),
                             dynamic_shapes=({1: M}, {1: N}, {1: M}, {1: N}, {1: N}))
    names = _op_names(ep)
    if backend == "triton":
        assert "knarpe.attention_core.default" in names and "knarpe.knn_select.default" in names, names
    else:
        assert not any(n.startswith("knarpe.") for n in names), names
    for M_, N_ in ((5, 8), (9, 13)):
        q, kv, qp, kp = _attn_scene(g, M=M_, N=N_, G=2)
        inv = torch.rand(2, N_, generator=g) < 0.2
        with torch.no_grad():
            got = ep.module()(q, kv, qp, kp, inv)
            want = attn(q, kv, qp, kp, 4, kv_invalid=inv, dist_limit=2.5)
        assert rel_err(got, want) <= 1e-6, f"{backend}: {rel_err(got, want):.2e} (seed {seed})"


@pytest.mark.parametrize("backend", BACKENDS)
def test_export_hptr(backend):
    seed = fresh_seed()
    model = _hptr(seed, backend)
    args = _hptr_inputs(seed)
    ep = torch.export.export(model, args)
    names = _op_names(ep)
    if backend == "triton":
        assert "knarpe.attention_core.default" in names and "knarpe.knn_select.default" in names, names
    args = _hptr_inputs(seed + 1)
    with torch.no_grad():
        got, want = ep.module()(*args), model(*args)
    assert torch.equal(got[0], want[0])
    for a, b in zip(got[1:], want[1:]):
        assert rel_err(a, b) <= 1e-5, f"{backend}: {rel_err(a, b):.2e} (seed {seed})"


def test_exported_triton_program_runs_the_reference_without_interpreter(monkeypatch):
    """The ops' CPU implementation: an exported program carrying knarpe ops runs anywhere."""
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend="triton" if HAVE_TRITON and INTERPRETER else "reference")
    attn.eval()
    q, kv, qp, kp = _attn_scene(g)
    ep = torch.export.export(attn, (q, kv, qp, kp, 3))
    monkeypatch.setattr(ops, "kernels_run_on", lambda t: False)
    with torch.no_grad():
        got = ep.module()(q, kv, qp, kp, 3)
        want = kk.KnarpeAttention(32, 2, d_rpe=16, backend="reference").eval()
        want.load_state_dict(attn.state_dict())
        want = want(q, kv, qp, kp, 3)
    assert rel_err(got, want) <= 1e-5


def test_onnx_export_reference_backend(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend="reference").eval()
    q, kv, qp, kp = _attn_scene(g)
    path = tmp_path / "knarpe.onnx"
    torch.onnx.export(attn, (q, kv, qp, kp, 3), str(path), dynamo=True)
    import onnx

    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}, "a non-standard op in the graph"
    # The export and the checker ran; say so in the report rather than pass without running it.
    ort = pytest.importorskip(
        "onnxruntime", reason="exported and checked; running the graph needs onnxruntime"
    )
    sess = ort.InferenceSession(str(path))
    feeds = {i.name: t.numpy() for i, t in zip(sess.get_inputs(), (q, kv, qp, kp))}
    got = torch.from_numpy(sess.run(None, feeds)[0])
    with torch.no_grad():
        assert rel_err(got, attn(q, kv, qp, kp, 3)) <= 1e-4


# --------------------------------------------------------------------------------------------
# autocast, deterministic backward
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
def test_autocast_output_dtype_like_linear(backend, dtype):
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend=backend)
    q, kv, qp, kp = _attn_scene(g)
    with torch.autocast("cpu", dtype=dtype):
        out = attn(q, kv, qp, kp, 3)
        lin = torch.nn.functional.linear(q, attn.out_proj_weight)
    assert out.dtype == lin.dtype == dtype
    out.float().sum().backward()
    assert attn.in_proj_weight.grad.dtype == torch.float32
    with torch.autocast("cpu", dtype=dtype):
        compiled = torch.compile(attn, fullgraph=True, backend="aot_eager")(q, kv, qp, kp, 3)
    assert compiled.dtype == dtype


@pytest.mark.parametrize("backend", BACKENDS)
def test_autocast_takes_q_and_kv_of_different_dtypes(backend):
    """Under autocast, q and kv may differ in dtype (a bf16 streaming step attends to map tokens
    encoded in fp32): the result is the one of both in the autocast dtype, as with F.linear.
    Outside autocast the mismatch stays a TypeError."""
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend=backend)
    q, kv, qp, kp = _attn_scene(g)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        want = attn(q.bfloat16(), kv.bfloat16(), qp, kp, 3)
        for q_in, kv_in in ((q, kv.bfloat16()), (q.bfloat16(), kv), (q, kv)):
            got = attn(q_in, kv_in, qp, kp, 3)
            assert got.dtype == torch.bfloat16 and torch.equal(got, want), (q_in.dtype, kv_in.dtype)
    with pytest.raises(TypeError, match="q and kv must have one dtype"):
        attn(q, kv.bfloat16(), qp, kp, 3)


@needs_interpreter
@pytest.mark.parametrize("det", [False, True])
def test_deterministic_algorithms_select_the_deterministic_backward(det, monkeypatch):
    from knarpe_kernels.triton import attention_bwd

    seen = []
    real = attention_bwd.attention_core_backward

    def spy(*args, **kwargs):
        seen.append(kwargs["deterministic"])
        return real(*args, **kwargs)

    monkeypatch.setattr(attention_bwd, "attention_core_backward", spy)
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend="triton")
    q, kv, qp, kp = _attn_scene(g)
    old = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(det, warn_only=True)
    try:
        attn(q, kv, qp, kp, 3).sum().backward()
    finally:
        torch.use_deterministic_algorithms(old)
    assert seen == [det]


# --------------------------------------------------------------------------------------------
# dispatch: forced backends and reasons
# --------------------------------------------------------------------------------------------
def test_forced_reference_never_calls_the_ops(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("an op ran for backend='reference'")

    monkeypatch.setattr(ops, "knn_select_op", boom)
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(32, 2, d_rpe=16, backend="reference")
    q, kv, qp, kp = _attn_scene(g)
    out = attn(q, kv, qp, kp, 3)
    assert out.shape == q.shape
    choice = attn.explain_backend(q, 3)
    assert choice.chosen == "reference" and choice.requested == "reference"


@needs_interpreter
def test_forced_triton_on_cpu_runs_the_ops_and_auto_explains_why_not():
    g = generator(fresh_seed())
    q, kv, qp, kp = _attn_scene(g)
    auto = kk.KnarpeAttention(32, 2, d_rpe=16)
    choice = auto.explain_backend(q, 3)
    assert choice.chosen == "reference" and "interpreter" in choice.refused["triton"]
    forced = kk.KnarpeAttention(32, 2, d_rpe=16, backend="triton")
    assert forced.explain_backend(q, 3).chosen == "triton"
    ep = torch.export.export(forced, (q, kv, qp, kp, 3))
    assert "knarpe.attention_core.default" in _op_names(ep)


# --------------------------------------------------------------------------------------------
# CUDA (skipped without a GPU)
# --------------------------------------------------------------------------------------------
@needs_cuda
@pytest.mark.parametrize("backend", ["triton", "reference"])
def test_cuda_compile_inductor_fullgraph_dynamic(backend):
    seed = fresh_seed()
    g = generator(seed)
    attn = kk.KnarpeAttention(64, 2, backend=backend).cuda()
    torch._dynamo.reset()
    compiled = torch.compile(attn, fullgraph=True, dynamic=True)
    for M, N in ((33, 70), (40, 90), (17, 31)):
        q, kv, qp, kp = (t.cuda() for t in _attn_scene(g, M=M, N=N, G=3, D=64))
        got = compiled(q, kv, qp, kp, 16)
        want = attn(q, kv, qp, kp, 16)
        assert rel_err(got, want) <= 1e-4, f"{backend}: {rel_err(got, want):.2e} (seed {seed})"
        got.sum().backward()


@needs_cuda
def test_cuda_export_and_run():
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(64, 2, backend="triton").cuda().eval()
    q, kv, qp, kp = (t.cuda() for t in _attn_scene(g, M=20, N=40, D=64))
    ep = torch.export.export(attn, (q, kv, qp, kp, 8))
    assert "knarpe.attention_core.default" in _op_names(ep)
    with torch.no_grad():
        assert rel_err(ep.module()(q, kv, qp, kp, 8), attn(q, kv, qp, kp, 8)) <= 1e-5


@needs_cuda
def test_cuda_graph_dropout_mask_changes_per_replay():
    """The seed is drawn on the device inside the graph: each replay draws a new mask."""
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(64, 2, dropout=0.5, backend="triton").cuda().train()
    q, kv, qp, kp = (t.cuda() for t in _attn_scene(g, M=20, N=40, D=64))
    static_out = None
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s), torch.no_grad():
        for _ in range(2):
            attn(q, kv, qp, kp, 8)
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with kk.gc_paused(), torch.cuda.graph(graph), torch.no_grad():
        static_out = attn(q, kv, qp, kp, 8)
    graph.replay()
    a = static_out.clone()
    graph.replay()
    assert not torch.equal(a, static_out)


@needs_cuda
def test_cuda_graph_of_compiled_call_equals_eager():
    g = generator(fresh_seed())
    attn = kk.KnarpeAttention(64, 2, backend="triton").cuda().eval()
    q, kv, qp, kp = (t.cuda() for t in _attn_scene(g, M=20, N=40, D=64))
    compiled = torch.compile(attn, fullgraph=True, mode="reduce-overhead")
    with torch.no_grad():
        for _ in range(3):
            got = compiled(q, kv, qp, kp, 8)
        assert rel_err(got, attn(q, kv, qp, kp, 8)) <= 1e-5
