"""Backend dispatch: what runs on CPU and why Triton does not, refusals with reasons, and the
import-time promises (no CUDA initialisation, no Triton import, debug logging on request)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import knarpe_kernels as kk
from knarpe_kernels import dispatch, functional
from knarpe_kernels.dispatch import Call, choose_backend
from helpers import fresh_seed, make_scene

REPO = Path(__file__).resolve().parents[1]
CUDA = torch.device("cuda")  # a device object only: creating it does not initialise CUDA


@pytest.fixture
def triton_installed(monkeypatch):
    """Pretend Triton is importable, so the checks after 'is it installed' are exercised everywhere."""
    monkeypatch.setattr(dispatch, "triton_available", lambda: None)
    monkeypatch.setattr(functional, "triton_available", lambda: None)


@pytest.fixture
def no_interpreter(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)


@pytest.fixture
def interpreter(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")


def scene(D=16, dtype=torch.float32):
    return make_scene(fresh_seed(), B=1, M=2, N=3, D=D, dtype=dtype, pose_dtype=torch.float32)


# --------------------------------------------------------------------------------------------
# CPU
# --------------------------------------------------------------------------------------------
def test_cpu_picks_reference_and_says_why_not_triton(no_interpreter):
    module = kk.KnarpeAttention(32, 2)
    q = torch.randn(1, 2, 32)
    for choice in (kk.explain_backend(q, module), module.explain_backend(q, k=8),
                   kk.explain_backend(q, d_model=32, n_head=2)):
        assert choice.requested == "auto" and choice.chosen == "reference"
        assert "interpreter" in choice.refused["triton"].lower(), choice.refused
        assert "native" in choice.refused and choice.refused["native"]
        text = str(choice)
        assert "'reference'" in text and "triton" in text and "native" in text


def test_cpu_picks_reference_even_with_interpreter(triton_installed, interpreter):
    """'auto' never picks the (slow) interpreter."""
    choice = kk.explain_backend(torch.randn(1, 2, 32), d_model=32, n_head=2)
    assert choice.chosen == "reference" and "TRITON_INTERPRET" in choice.refused["triton"]


def test_reference_requested_refuses_nothing():
    choice = kk.explain_backend(torch.randn(1, 2, 16), kk.KnarpeAttention(16, 2, backend="reference"))
    assert choice.chosen == "reference" and choice.refused == {}


def test_triton_on_cpu_without_interpreter_raises(triton_installed, no_interpreter):
    sc = scene()
    module = kk.KnarpeAttention(16, 2, backend="triton")
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 2)
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        kk.explain_backend(sc["q"], module)
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        kk.knn_select(sc["q_pose"], sc["kv_pose"], 2, backend="triton")


def test_triton_on_cpu_without_interpreter_raises_as_installed(no_interpreter):
    """The same, with whatever is really installed: the message says what to do."""
    sc = scene()
    module = kk.KnarpeAttention(16, 2, backend="triton")
    with pytest.raises(RuntimeError, match=r"TRITON_INTERPRET|triton is not installed"):
        module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 2)
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        kk.knn_select(sc["q_pose"], sc["kv_pose"], 2, backend="triton")


def test_triton_with_interpreter_refuses_unsupported_d_head(triton_installed, interpreter):
    sc = scene(D=48)
    module = kk.KnarpeAttention(48, 2, backend="triton")  # d_head = 24
    with pytest.raises(RuntimeError, match="d_head"):
        module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 2)
    with pytest.raises(RuntimeError, match="d_head = 24"):
        kk.explain_backend(sc["q"], module)


def test_triton_with_interpreter_float64(triton_installed, interpreter):
    """float64 follows dispatch.TRITON_DTYPES (the brief said 'refused'; the lead has since added it)."""
    if torch.float64 in dispatch.TRITON_DTYPES:
        pytest.skip("float64 is a Triton dtype now: nothing to refuse on a CPU forward")
    sc = scene(D=32, dtype=torch.float64)
    module = kk.KnarpeAttention(32, 2, backend="triton").double()  # d_head 16: only the dtype is wrong
    with pytest.raises(RuntimeError, match=r"dtype.*float64"):
        module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 2)


def test_native_requested_says_why():
    sc = scene()
    module = kk.KnarpeAttention(16, 2, backend="native")
    with pytest.raises(RuntimeError, match="native"):
        module(sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"], 2)


def test_bad_backend_names():
    call = Call(device=torch.device("cpu"), dtype=torch.float32, d_head=8, d_rpe=16, k=4)
    for bad in ("cuda", "Triton", "torch"):
        with pytest.raises(ValueError, match=r"^backend\b"):
            choose_backend(call, bad)
        with pytest.raises(ValueError, match=r"^backend\b"):
            kk.explain_backend(torch.zeros(1, 1, 16), d_model=16, n_head=2, backend=bad)
    with pytest.raises(ValueError, match="d_model"):
        kk.explain_backend(torch.zeros(1, 1, 16))


def test_autocast_changes_the_compute_dtype():
    q = torch.randn(1, 2, 16)
    assert dispatch.compute_dtype(q) == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert dispatch.compute_dtype(q) == torch.bfloat16
        assert dispatch.compute_dtype(torch.zeros(2, dtype=torch.int64)) == torch.int64


def test_meta_tensors_are_explained_not_crashed():
    """A device autocast does not know ('meta': shape inference, deferred init) must still dispatch."""
    q = torch.randn(1, 2, 16, device="meta")
    choice = kk.explain_backend(q, d_model=16, n_head=2)
    assert choice.chosen == "reference"
    assert "meta" in choice.refused["triton"] or "not installed" in choice.refused["triton"]


# --------------------------------------------------------------------------------------------
# the decision table, for a CUDA call (no CUDA needed: Call only carries metadata)
# --------------------------------------------------------------------------------------------
def cuda_call(**kw):
    base = dict(device=CUDA, dtype=torch.float32, d_head=64, d_rpe=256, k=36, groups=1, needs_grad=False)
    base.update(kw)
    return Call(**base)


def test_cuda_supported_call_picks_triton(triton_installed):
    for kw in (dict(), dict(dtype=torch.bfloat16), dict(dtype=torch.float16, d_head=32, k=360, groups=6),
               dict(d_head=16, d_rpe=64), dict(d_head=128, d_rpe=512)):
        choice = choose_backend(cuda_call(**kw), "auto")
        assert choice.chosen == "triton", (kw, choice)


@pytest.mark.parametrize("kw, words", [
    (dict(d_head=24), "d_head"),
    (dict(d_head=256), "d_head"),
    (dict(dtype=torch.complex64), "dtype"),
    (dict(dtype=torch.float8_e4m3fn), "dtype"),
    (dict(d_rpe=dispatch.TRITON_MAX_D_RPE + 8), "d_rpe"),
    (dict(k=dispatch.TRITON_MAX_K + 1), "k = "),
], ids=["d_head24", "d_head256", "complex64", "float8", "d_rpe_large", "k_large"])
def test_cuda_unsupported_call_falls_back_with_reason(triton_installed, kw, words):
    choice = choose_backend(cuda_call(**kw), "auto")
    assert choice.chosen == "reference"
    assert words in choice.refused["triton"], choice.refused
    with pytest.raises(RuntimeError, match=words.strip()):
        choose_backend(cuda_call(**kw), "triton")


def test_float64_on_cuda_refuses_triton_with_the_reason(triton_installed):
    """Triton 3.6 cannot compile the kernels' float64 dots for sm_90: float64 runs on the GPU
    through the reference, and through the Triton kernels only under the interpreter."""
    choice = choose_backend(cuda_call(dtype=torch.float64))
    assert choice.chosen == "reference"
    assert "float64" in choice.refused["triton"] and "interpreter" in choice.refused["triton"]


def test_other_devices_refuse_triton(triton_installed):
    choice = choose_backend(cuda_call(device=torch.device("meta")), "auto")
    assert choice.chosen == "reference" and "meta" in choice.refused["triton"]


def test_missing_triton_is_a_reason(monkeypatch):
    monkeypatch.setattr(dispatch, "triton_available", lambda: "triton is not installed (test)")
    choice = choose_backend(cuda_call(), "auto")
    assert choice.chosen == "reference" and "not installed" in choice.refused["triton"]


# --------------------------------------------------------------------------------------------
# import-time promises and logging (fresh interpreters)
# --------------------------------------------------------------------------------------------
def _run(code, **env_overrides):
    env = {k: v for k, v in os.environ.items() if k not in ("KNARPE_LOG", "TRITON_INTERPRET")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.update(env_overrides)
    return subprocess.run([sys.executable, "-c", code], cwd=str(REPO), env=env, capture_output=True, text=True,
                          timeout=120)


FORWARD = ("import torch, knarpe_kernels as kk; m = kk.KnarpeAttention(16, 2); "
           "q = torch.randn(1, 3, 16); p = torch.randn(1, 3, 3); "
           "m(q, q, p, p, 2).sum().backward(); print(kk.explain_backend(q, m))")


def test_import_initialises_no_cuda_and_imports_no_triton():
    code = ("import sys, knarpe_kernels, torch; "
            "assert 'triton' not in sys.modules, 'triton imported'; "
            "assert not torch.cuda.is_initialized(), 'CUDA initialised'; "
            "assert 'hptr' not in sys.modules, 'the kernel package imported hptr'; "
            + FORWARD.replace("import torch, knarpe_kernels as kk; ", "import knarpe_kernels as kk; ")
            + "; assert 'triton' not in sys.modules, 'a CPU forward imported triton'"
            "; assert not torch.cuda.is_initialized(), 'a CPU forward initialised CUDA'")
    r = _run(code)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[knarpe]" not in r.stderr, "logging without KNARPE_LOG"


def test_knarpe_log_debug_prints_the_choice():
    r = _run(FORWARD, KNARPE_LOG="debug")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[knarpe]" in r.stderr and "backend 'reference'" in r.stderr, r.stderr[-3000:]
    assert "triton: not used" in r.stderr, r.stderr[-3000:]


def test_gc_paused_collects_first_then_keeps_the_collector_off():
    """A CUDA-graph capture runs inside gc_paused: dead cycles (an earlier graph held by its own
    replay closure) are collected before it, never by a collection in the middle of it."""
    import gc
    import weakref

    class Node:
        pass

    node = Node()
    node.self = node  # a dead cycle once the name goes
    alive = weakref.ref(node)
    del node
    assert gc.isenabled()
    with kk.gc_paused():
        assert alive() is None  # collected on entry
        assert not gc.isenabled()
        with kk.gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # the inner exit keeps the outer pause
    assert gc.isenabled()
    with pytest.raises(RuntimeError, match="inside"):
        with kk.gc_paused():
            raise RuntimeError("inside")
    assert gc.isenabled()
    gc.disable()
    try:
        with kk.gc_paused():
            pass
        assert not gc.isenabled()  # a caller's own pause is left as it was
    finally:
        gc.enable()
