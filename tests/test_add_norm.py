"""The residual add + layer norm kernel (knarpe_kernels.triton.add_norm) against torch, and its
use in the HPTR layers (hptr.layers.add_then_norm), through the Triton interpreter."""

from __future__ import annotations

import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

pytest.importorskip("triton")

from knarpe_kernels.triton import add_norm  # noqa: E402

from helpers import fresh_seed, rel_err  # noqa: E402

DEVICE = "cpu" if os.environ.get("TRITON_INTERPRET") == "1" else "cuda"
# (id, leading shape, D, dtype, affine): rows not a multiple of the block, D not a power of two
CASES = [
    ("hptr-bf16", (3, 64), 256, torch.bfloat16, True),
    ("hptr-fp32", (1, 40), 256, torch.float32, True),
    ("odd-D-fp32", (7,), 48, torch.float32, True),
    ("odd-rows-fp16", (2, 5, 3), 96, torch.float16, True),
    ("no-affine-fp32", (33,), 64, torch.float32, False),
    ("one-column-fp32", (9,), 1, torch.float32, True),
]


@pytest.fixture(autouse=True)
def poison_outputs(monkeypatch):
    monkeypatch.setattr(add_norm, "POISON_OUTPUTS", True)


@pytest.mark.parametrize("case_id,lead,D,dtype,affine", CASES, ids=[c[0] for c in CASES])
def test_add_layer_norm_matches_torch(case_id, lead, D, dtype, affine):
    g = torch.Generator().manual_seed(fresh_seed())
    x = (torch.randn(*lead, D, generator=g) * 3 + 1).to(dtype).to(DEVICE)
    a = torch.randn(*lead, D, generator=g).to(dtype).to(DEVICE)
    w = (torch.rand(D, generator=g) + 0.5).to(dtype).to(DEVICE) if affine else None
    b = torch.randn(D, generator=g).to(dtype).to(DEVICE) if affine else None
    t, n = add_norm.add_layer_norm(x, a, w, b, 1e-5)
    want_t = x + a
    assert t.dtype == n.dtype == dtype and not t.isnan().any() and not n.isnan().any(), case_id
    # 16 bits: one unit of the last place (rounding to nearest needs half; the plain interpreter,
    # KNARPE_PLAIN_INTERPRETER=1, truncates)
    ulp = {torch.float32: 1e-6, torch.bfloat16: 2.0 ** -7, torch.float16: 2.0 ** -10}[dtype]
    assert torch.allclose(t.double(), want_t.double(), rtol=ulp, atol=ulp), case_id
    # the norm of the sum as stored, computed in fp32 and rounded once
    want_n = F.layer_norm(t.double(), (D,), None if w is None else w.double(), None if b is None else b.double(),
                          1e-5)
    assert rel_err(n, want_n) <= (1e-5 if dtype == torch.float32 else 1e-2), case_id


def test_add_layer_norm_empty():
    x = torch.empty(0, 16, device=DEVICE)
    t, n = add_norm.add_layer_norm(x, x, None, None, 1e-5)
    assert t.shape == n.shape == (0, 16)


def _layer(backend, seed, **kwargs):
    from hptr.layers import TransformerLayer

    torch.manual_seed(seed)
    layer = TransformerLayer(32, 2, 64, 0.0, backend=backend, **kwargs).eval()
    with torch.no_grad():
        for p in layer.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return layer


@pytest.mark.parametrize("self_attention", [None, "knarpe"], ids=["encoder", "knarpe-self"])
def test_layer_with_fused_add_norm_matches_unfused(self_attention, monkeypatch):
    """A TransformerLayer on the triton backend in inference: each residual sum and the next norm
    in one launch, the same output as with FUSED_ADD_NORM off (fp32 to rounding), and the
    launches counted: 2 (or 1 without self-attention) kernels instead of 2 adds and 2 norms."""
    import hptr.layers as layers
    from knarpe_kernels import knn_select

    seed = fresh_seed()
    g = torch.Generator().manual_seed(seed)
    layer = _layer("triton", seed, self_attention=self_attention)
    B, M, N = 2, 7, 11
    x, ctx = torch.randn(B, M, 32, generator=g), torch.randn(B, N, 32, generator=g)
    x_pose, ctx_pose = torch.randn(B, M, 3, generator=g) * 3, torch.randn(B, N, 3, generator=g) * 3
    knn = knn_select(x_pose, ctx_pose, 5, backend="reference")
    self_knn = knn_select(x_pose, x_pose, 4, backend="reference") if self_attention else None
    launches = []
    real = add_norm.add_layer_norm
    monkeypatch.setattr(add_norm, "add_layer_norm", lambda *a, **k: launches.append(1) or real(*a, **k))
    with torch.no_grad():
        got = layer(x, x_pose, ctx, ctx_pose, knn, self_knn=self_knn)
        assert len(launches) == (2 if self_attention else 1)
        monkeypatch.setattr(layers, "FUSED_ADD_NORM", False)
        want = layer(x, x_pose, ctx, ctx_pose, knn, self_knn=self_knn)
    assert len(launches) == (2 if self_attention else 1)
    assert rel_err(got, want) <= 1e-5, f"seed {seed}"


def test_add_then_norm_falls_back(monkeypatch):
    """The plain two ops where the kernel does not apply: autograd, a hook on the norm, mixed
    dtypes, a strided input, the reference backend's layers."""
    from hptr.layers import LayerNorm, add_then_norm

    calls = []
    real = add_norm.add_layer_norm
    monkeypatch.setattr(add_norm, "add_layer_norm", lambda *a, **k: calls.append(1) or real(*a, **k))
    g = torch.Generator().manual_seed(fresh_seed())
    norm = LayerNorm(16)
    x, a = torch.randn(4, 16, generator=g), torch.randn(4, 16, generator=g)
    with torch.no_grad():
        t, n = add_then_norm(x, a, norm)
        assert calls == [1] and torch.equal(t, x + a) and rel_err(n, norm(x + a)) <= 1e-5
        calls.clear()
        add_then_norm(x, a, norm, fused=False)  # a layer on the reference backend
        add_then_norm(x, a.bfloat16(), norm)  # mixed dtypes
        strided = torch.randn(16, 4, generator=g).t()
        t, n = add_then_norm(strided, a, norm)
        assert torch.equal(t, strided + a) and torch.equal(n, norm(strided + a))
        hooked = LayerNorm(16)
        hooked.register_forward_hook(lambda m, i, o: o * 2)
        t, n = add_then_norm(x, a, hooked)
        assert torch.equal(n, hooked(x + a))  # the hook ran
    t, n = add_then_norm(x.requires_grad_(), a, norm)
    n.sum().backward()
    assert calls == [] and x.grad is not None
