"""The interpreter memo of tests/conftest.py (triton_interpreter_memo.py) changes no result: every
kernel family run with it and on the plain interpreter, compared bit for bit."""

from __future__ import annotations

import os
from typing import Dict, List

import pytest
import torch

pytest.importorskip("triton")

import knarpe_kernels as kk  # noqa: E402
import triton_interpreter_memo as memo  # noqa: E402
from helpers import fresh_seed, generator, load_params, make_params, make_scene  # noqa: E402

pytestmark = pytest.mark.skipif(os.environ.get("TRITON_INTERPRET") != "1" or not memo.installed(),
                                reason="needs TRITON_INTERPRET=1 and the memo installed")


def _every_kernel(seed: int) -> Dict[str, torch.Tensor]:
    """Outputs and gradients of: the KNN kernel; for G = 1 (heads kernels) and G = 3 (tensor-core
    kernels), the one-launch selection + attention with the atomic backward, the attention fed a
    selection with the deterministic backward, and a bf16 (autocast) forward."""
    D, H, k = 32, 2, 5
    out: Dict[str, torch.Tensor] = {}
    for G in (None, 3):
        scene = make_scene(seed, B=1, M=5, N=9, D=D, G=G, dtype=torch.float32, kv_invalid_frac=0.2)
        attn = load_params(kk.KnarpeAttention(D, H, backend="triton"), make_params(seed, D, dtype=torch.float32))
        poses = dict(q_pose=scene["q_pose"], kv_pose=scene["kv_pose"], kv_invalid=scene["kv_invalid"])
        knn = kk.knn_select(scene["q_pose"], scene["kv_pose"], k, kv_invalid=scene["kv_invalid"], backend="triton")
        out[f"G{G} knn idx"], out[f"G{G} knn masked"] = knn
        weights = torch.randn(scene["q"].shape, generator=generator(seed + 1))
        # each selection path once with each scatter: one-launch + atomic, given + deterministic
        for selection, deterministic in (("one_launch", False), ("given_knn", True)):
            extra = {"k": k} if selection == "one_launch" else {"knn": knn}
            q = scene["q"].clone().requires_grad_()
            kv = scene["kv"].clone().requires_grad_()
            attn.zero_grad(set_to_none=True)
            was = torch.are_deterministic_algorithms_enabled()
            torch.use_deterministic_algorithms(deterministic)
            try:
                y = attn(q, kv, **poses, **extra)
                (y * weights).sum().backward()
            finally:
                torch.use_deterministic_algorithms(was)
            tag = f"G{G} {selection} det={deterministic}"
            out[f"{tag} out"], out[f"{tag} dq"], out[f"{tag} dkv"] = y.detach(), q.grad, kv.grad
            out.update({f"{tag} d{n}": p.grad for n, p in attn.named_parameters()})
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            out[f"G{G} one_launch bf16 out"] = attn(scene["q"], scene["kv"], **poses, k=k)
    return out


def test_interpreter_memo_is_bitwise_neutral():
    seed = fresh_seed()
    with_memo = _every_kernel(seed)
    memo.uninstall()
    try:
        plain = _every_kernel(seed)
    finally:
        assert memo.install()
    assert with_memo.keys() == plain.keys()
    differ: List[str] = [name for name, t in with_memo.items() if not torch.equal(t, plain[name])]
    assert not differ, f"the memo changed {differ} (seed {seed})"
    assert all(torch.isfinite(t.float()).all() for t in with_memo.values() if t.is_floating_point())
