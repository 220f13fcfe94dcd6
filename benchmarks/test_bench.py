"""pytest-benchmark cases of one KNARPE layer forward.

    pytest benchmarks/ --benchmark-only                       # CPU: small shapes, reference backend
    TRITON_INTERPRET=1 pytest benchmarks/ --benchmark-only    # + Triton through the interpreter (tiny)
    pytest benchmarks/ --benchmark-only  (on a CUDA machine)  # + the paper shapes, reference and Triton

Implementations: ``ref-eager`` (dense KNN + reference attention, pure PyTorch), ``triton-fused``
(selection inside the kernel) and ``triton-preknn`` (selection given). On CUDA every timed
call ends with a synchronize. These are pytest-benchmark's host-clock statistics; the GPU
numbers the docs quote come from benchmarks/gpu_check.py (CUDA events, L2 flushed).
"""

from __future__ import annotations

import dataclasses
import os
import types

import pytest
import torch

from benchmarks import cases as C
from benchmarks.bench_forward import VARIANTS, Call

pytest.importorskip("pytest_benchmark")

CUDA = torch.cuda.is_available()
INTERP = os.environ.get("TRITON_INTERPRET") == "1"


def _has_triton() -> bool:
    try:
        import triton  # noqa: F401

        return True
    except Exception:  # noqa: BLE001
        return False


def _interp_case(case: C.Case) -> C.Case:
    """An even smaller version for the Triton interpreter (a few seconds per call)."""
    t = C.tiny(case, D=32, H=2, d_rpe=16)
    n_map, n_tl, n_agent = min(t.n_map, 24), min(t.n_tl, 3), min(t.n_agent, 4)
    N = n_map + n_tl + n_agent
    M = N if t.q_kind == "self" else (n_agent if t.q_kind == "kv-agent" else min(t.M, 5))
    return dataclasses.replace(t, M=M, N=N, k=min(t.k, 7), n_map=n_map, n_tl=n_tl, n_agent=n_agent,
                               name=t.name + " (interp)")


CPU_BASE = [C.find_case(n) for n in ("intra-map B=1", "enhance-TL", "anchor-to-all B=1", "many agents")]


def _params():
    out = []
    for case in CPU_BASE:
        small = C.tiny(case)
        for v in ("fp32", "bf16-autocast"):
            out.append(pytest.param("cpu", small, v, "ref-eager", id=f"cpu-{small.name}-{v}-ref-eager"))
    for case in CPU_BASE[:3]:
        small = _interp_case(case)
        for impl in ("triton-fused", "triton-preknn"):
            marks = [pytest.mark.skipif(not (INTERP and _has_triton()),
                                        reason="Triton on CPU needs TRITON_INTERPRET=1 (set before pytest starts)")]
            out.append(pytest.param("cpu", small, "fp32", impl, marks=marks, id=f"cpu-{small.name}-fp32-{impl}"))
    for case in C.CASES:
        for v in ("fp32", "bf16-autocast"):
            for impl in ("ref-eager", "triton-fused", "triton-preknn"):
                marks = [pytest.mark.skipif(not CUDA, reason="needs a CUDA device")]
                out.append(pytest.param("cuda", case, v, impl, marks=marks, id=f"cuda-{case.name}-{v}-{impl}"))
    return out


@pytest.mark.parametrize("device,case,variant,impl", _params())
def test_forward(benchmark, device, case, variant, impl):
    dev = torch.device(device)
    ctx = types.SimpleNamespace(device=dev)
    scene = C.make_scene(case, dev, seed=1)
    module = C.make_module(case, dev, seed=2)
    call = Call(ctx, case, VARIANTS[variant], scene, module,
                knn_backend="triton" if (device == "cpu" and impl.startswith("triton")) else "auto")
    if impl == "triton-preknn":
        call.precompute_knn()
    fn = call.impl(impl)

    def run():
        out = fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return out

    benchmark.group = f"{device} {case.name} [{case.shape_str()}]"
    benchmark.extra_info.update(case=case.name, B=case.B, M=case.M, N=case.N, k=case.k, G=case.G, D=case.D,
                                variant=variant, impl=impl)
    if device == "cpu" and impl.startswith("triton"):
        out = benchmark.pedantic(run, rounds=2, iterations=1, warmup_rounds=1)
    else:
        out = benchmark(run)
    assert torch.isfinite(out.float()).all()
    assert out.shape == call.sc["q"].shape
