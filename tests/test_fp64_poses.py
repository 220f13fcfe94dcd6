"""Poses in float64 with fp32 or 16-bit features, on every forward path and the backward: the
kernels keep the geometry (relative poses, angles, sin / cos) in fp64 and must match the float64
reference. Runs through the Triton interpreter on CPU (CI) and on the card (gpu_check's gputests
phase), where it guards a compiler failure: Triton 3.6 could not compile the tensor-core
forward with "ieee" dots (fp32 features) at BLOCK_K = 16 once the poses were fp64 (session 48;
``attention_fwd.fp64_geometry_block_k``). Users meet this case whenever poses come from numpy
float64 arrays.
"""

from __future__ import annotations

import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest
import torch

pytest.importorskip("triton")

import knarpe_kernels as kk  # noqa: E402
from knarpe_kernels.triton import attention_fwd  # noqa: E402

from helpers import assert_layer_output, fresh_seed, make_scene, reference_and_fast, rel_err  # noqa: E402

ON_CPU_INTERPRETER = os.environ.get("TRITON_INTERPRET") == "1"
if not ON_CPU_INTERPRETER and not torch.cuda.is_available():
    pytest.skip("needs TRITON_INTERPRET=1 (CPU) or a CUDA device", allow_module_level=True)
DEVICE = "cpu" if ON_CPU_INTERPRETER else "cuda"
TOL = {torch.float32: 1e-5, torch.bfloat16: 1e-2}
GRAD_TOL = {torch.float32: 1e-4}


@pytest.fixture(autouse=True)
def poison_outputs(monkeypatch):
    monkeypatch.setattr(attention_fwd, "POISON_OUTPUTS", True)


def _scene(seed, **kwargs):
    return make_scene(seed, dtype=torch.float64, pose_dtype=torch.float64, device=DEVICE, **kwargs)


PATHS = {
    # id: (G, module-level knobs of attention_fwd, selection given)
    "heads_G1": (None, dict(HEADS_KERNEL=True), True),
    "tensor_core_G1": (None, dict(HEADS_KERNEL=False), True),
    "one_launch_G1": (None, dict(FUSE_SELECTION=True), False),
    "two_launches_G1": (None, dict(FUSE_SELECTION=False), False),
    "tensor_core_G6": (6, dict(), True),
    "one_launch_G6": (6, dict(FUSE_SELECTION=True), False),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
@pytest.mark.parametrize("path", list(PATHS))
def test_forward_with_fp64_poses(path, dtype, monkeypatch):
    G, knobs, given = PATHS[path]
    for name, value in knobs.items():
        monkeypatch.setattr(attention_fwd, name, value)
    seed = fresh_seed()
    msg = f"[{path} seed={seed}]"
    B, M, N, D, H, k = 2, 5, 29, 32, 2, 9
    scene = _scene(seed, B=B, M=M, N=N, D=D, G=G, kv_invalid_frac=0.2, q_invalid_frac=0.2)
    ref, fast = reference_and_fast(seed, D, H, 16, True, dtype, DEVICE)
    q, kv = scene["q"].to(dtype), scene["kv"].to(dtype)
    knn_ref = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                            backend="reference")
    with torch.no_grad():
        expect = ref(q.double(), kv.double(), scene["q_pose"], scene["kv_pose"], knn=knn_ref,
                     q_invalid=scene["q_invalid"])
        if given:
            out = fast(q, kv, scene["q_pose"], scene["kv_pose"], knn=knn_ref, q_invalid=scene["q_invalid"])
        else:
            out, (idx, masked) = fast(q, kv, scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"],
                                      q_invalid=scene["q_invalid"], return_knn=True)
            n_ok = ~masked
            assert torch.equal(idx[n_ok], knn_ref[0][n_ok]), f"{msg} selection differs from the reference"
    assert_layer_output(out, expect, dtype, q.shape, TOL[dtype], knn_ref[1], scene["q_invalid"], msg)


@pytest.mark.parametrize("G", [None, 6], ids=["G1", "G6"])
def test_training_gradients_with_fp64_poses(G):
    """out and the gradients of (out * w).sum() w.r.t. q, kv and every parameter, fp32 features
    and fp64 poses, against the float64 reference."""
    seed = fresh_seed()
    msg = f"[G={G} seed={seed}]"
    D, H, k = 32, 2, 7
    scene = _scene(seed, B=2, M=4, N=23, D=D, G=G, kv_invalid_frac=0.2)
    ref, fast = reference_and_fast(seed, D, H, 16, True, torch.float32, DEVICE)
    w = torch.randn(scene["q"].shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(DEVICE)

    def grads(module, dt):
        q = scene["q"].to(dt).requires_grad_()
        kv = scene["kv"].to(dt).requires_grad_()
        out = module(q, kv, scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"])
        (out.double() * w).sum().backward()
        return [out, q.grad, kv.grad] + [p.grad for p in module.parameters()]

    got, want = grads(fast, torch.float32), grads(ref, torch.float64)
    names = ["out", "dq", "dkv"] + [n for n, _ in fast.named_parameters()]
    for name, a, b in zip(names, got, want):
        err = rel_err(a, b)
        assert err <= GRAD_TOL[torch.float32], f"{msg} {name}: rel err {err:.2e}"
