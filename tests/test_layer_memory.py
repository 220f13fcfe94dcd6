"""benchmarks/layer_memory.py, the CPU trace of a layer's training-call peak: its extrapolation
holds, the fused path keeps a fraction of the reference's bytes, and the triton backend's
training call keeps no fp32 sigma past the forward (KnarpeLayer, as KnarpeCoreValue before it, keeps
it in the compute dtype) and never copies dsigma."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import layer_memory as L  # noqa: E402

CASE = "intra-map B=3"
ON_INTERPRETER = os.environ.get("TRITON_INTERPRET") == "1"


def test_peak_extrapolates_from_two_sizes():
    """The reference backend's peak at 12 tokens from its traces at 6 and 9 (same op sequence),
    within 1 %; the op sequences of every size agree."""
    traces = [L.trace_call(L.layer_case(CASE, n), "reference", "bf16") for n in (6, 9, 12)]
    assert traces[0].ops == traces[1].ops == traces[2].ops
    peak, _, _, _ = L.extrapolated_peak(CASE, "reference", "bf16", 12, (6, 9))
    assert abs(peak - max(traces[2].timeline) / 2**20) <= 0.01 * peak


@pytest.mark.skipif(not ON_INTERPRETER, reason="the triton backend on CPU tensors needs TRITON_INTERPRET=1")
def test_triton_training_call_keeps_little_and_no_fp32_sigma():
    """At the extrapolated peak of a 1024-token call: the triton backend below a third of the
    reference's; of the [B, M, 1, H, d_rpe] tensors the forward made only q-hat and sigma are
    alive, both bf16; no dsigma copy."""
    small = (6, 12)
    ref_peak, _, _, _ = L.extrapolated_peak(CASE, "reference", "bf16", 1024, small)
    peak, at, _, _ = L.extrapolated_peak(CASE, "triton", "bf16", 1024, small)
    assert peak * 3 < ref_peak, (peak, ref_peak)
    case = L.layer_case(CASE, small[1])
    labels = [label for _, label in L.trace_call(case, "triton", "bf16", keep={at}).snapshots[at]]
    # (rows, H, d_rpe) tensors, by query ([B, M, 1, ...]) or flat ([B M, ...]: the layer node's q-hat)
    shapes = (f"[{case.B}, {small[1]}, 1, {case.H}, {case.d_rpe}]", f"[{case.B * small[1]}, {case.H}, {case.d_rpe}]")
    kept = [label for label in labels if label.startswith("forward") and any(s in label for s in shapes)]
    assert len(kept) == 2 and all("bfloat16" in label for label in kept), labels
    assert not any(label.startswith("backward clone") and any(s in label for s in shapes) for label in labels), labels


@pytest.mark.skipif(not ON_INTERPRETER, reason="the triton backend on CPU tensors needs TRITON_INTERPRET=1")
def test_triton_inference_call_keeps_one_16_bit_copy_of_the_tokens():
    """A no-grad self-attention call under bf16 autocast with one padding mask (v26): at no op is
    an fp32 copy of the tokens or an fp32 sigma alive, and at most one bf16 copy of the tokens
    (zeroed once for q and kv), which is gone before the output projection."""
    tokens = 12
    case = L.layer_case("intra-map B=1", tokens)
    ops = L.trace_call(case, "triton", "bf16", training=False).ops
    traced = L.trace_call(case, "triton", "bf16", keep=set(range(len(ops))), training=False)
    token_shape, sigma_shape = f"[1, {tokens}, {case.D}]", f"[1, {tokens}, 1, {case.H}, {case.d_rpe}]"
    copies_alive = []
    for at in range(len(ops)):
        labels = [label for _, label in traced.snapshots[at]]
        assert not any(f"{token_shape} float32" in label for label in labels), (ops[at], labels)
        assert not any(f"{sigma_shape} float32" in label for label in labels), (ops[at], labels)
        copies_alive.append(sum(f"{token_shape} bfloat16" in label for label in labels))
    assert max(copies_alive) == 1, copies_alive
    assert copies_alive[-1] == 0, "the tokens' copy outlived the call"
    last_use = max(i for i, n in enumerate(copies_alive) if n)
    assert any("mm" in op for op in ops[last_use + 1:]), "the copy was alive at the output projection"


def test_cross_attention_cases_are_traced_at_full_size():
    full = L.layer_case("enhance-TL", 64)
    assert (full.M, full.N, full.k) == (40, 1024, 72) and not L.scales("enhance-TL")
    assert L.layer_case("intra-map B=3", 64).N == 64 and L.scales("intra-map B=3")
    with pytest.raises(ValueError, match="case: expected one of"):
        L.layer_case("no such case", 64)
