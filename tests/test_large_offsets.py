"""Index arithmetic past 2**31 elements in the fused forward and backward.

A key buffer kv_proj [B, N, 2D] can exceed 2**31 elements two ways: within one batch element
(row offset nbr * 2D, "rows" layout) and across them (batch offset b * N * 2D, "batch" layout).
Either offset computed in int32 wraps and reads or writes the wrong row, or faults. The
interpreter wraps int32 arithmetic as the GPU does, so the CPU runs catch it too.

The check (``far_rows_case``): only the selected rows of the last batch element hold data, every
other row is NaN, and each kernel must give, bit for bit, what it gives on those rows alone with
the selection remapped. The other batch elements have no neighbour: their outputs must be exactly
0 (lse -inf), their key gradients exactly 0.

Cost. Each big forward case holds a ~4.3 GB fp16 buffer; both layouts run in one test, one after
the other, so that pytest-xdist's workers do not each hold one. On the CPU the one-launch
selection (which scans all N keys per query, ~75 s per 266k keys in the interpreter) and the
backward (its fp32 key gradient alone is 8.6 GB; the deterministic key kernel runs one program
per key) run on small shapes only; their big cases run on CUDA (benchmarks/gpu_check.py's
gputests phase: TRITON_INTERPRET=0).
"""

from __future__ import annotations

import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

pytest.importorskip("triton")

from knarpe_kernels.triton import attention_bwd, attention_fwd  # noqa: E402

from helpers import far_rows_case, fresh_seed, rel_err  # noqa: E402

ON_CPU_INTERPRETER = os.environ.get("TRITON_INTERPRET") == "1"
if not ON_CPU_INTERPRETER and not torch.cuda.is_available():
    pytest.skip("needs TRITON_INTERPRET=1 (CPU) or a CUDA device", allow_module_level=True)
DEVICE = "cpu" if ON_CPU_INTERPRETER else "cuda"
cuda_only = pytest.mark.skipif(DEVICE != "cuda", reason="too big or too slow for the interpreter; runs on CUDA")


@pytest.fixture(autouse=True)
def fp16_tensor_core_backward(monkeypatch):
    """These checks are of the kernels' index arithmetic: the fp16 tensor-core backward kernel
    runs here whatever the switch says (attention_bwd.FP16_TENSOR_CORE_BACKWARD)."""
    monkeypatch.setattr(attention_bwd, "FP16_TENSOR_CORE_BACKWARD", True)


M, K, H, DH, D_RPE = 3, 13, 4, 32, 16
D = H * DH
DTYPE = torch.float16


def rows_layout_n() -> int:
    """N for one batch element whose last 4096 rows start past 2**31 elements of kv_proj."""
    return 2**31 // (2 * D) + 4096


def batch_layout(batch: int = 65):
    """(batch, N): the last element starts past 2**31 elements, each element alone well below."""
    return batch, 2**31 // ((batch - 1) * 2 * D) + 4096


# (id, G, kernel knobs, one-launch selection)
FORWARD_PATHS = [
    ("heads_G1", 1, {}, False),
    ("tensor_core_G1", 1, {"HEADS_KERNEL": False}, False),
    ("tensor_core_G6", 6, {}, False),
    ("tensor_core_compact_G6", 6, {"COMPACT_HEADS": True}, False),
    ("one_launch_G1", 1, {}, True),
    ("one_launch_compact_G6", 6, {"COMPACT_HEADS": True}, True),
]


@pytest.fixture(autouse=True)
def poison_outputs(monkeypatch):
    monkeypatch.setattr(attention_fwd, "POISON_OUTPUTS", True)
    monkeypatch.setattr(attention_bwd, "POISON_OUTPUTS", True)


def _check_forward(c, batch, paths, gen, monkeypatch, label):
    for name, G, knobs, one_launch in paths:
        msg = f"[{label} {name}]"
        q_scaled = torch.randn(batch, M, G, D, generator=gen).to(DTYPE).to(DEVICE)
        qhat = torch.randn(batch, M, G, H, D_RPE, generator=gen).to(DTYPE).to(DEVICE)
        if one_launch:  # the kernel selects among the valid keys itself
            big_sel, small_sel = dict(kv_invalid=c["kv_invalid"], fuse_selection=True), dict(fuse_selection=True)
        else:
            big_sel, small_sel = dict(knn=(c["idx"], c["masked"])), dict(knn=(c["idx_small"], c["masked_small"]))
        with monkeypatch.context() as mp:
            for knob, value in knobs.items():
                mp.setattr(attention_fwd, knob, value)
            big = attention_fwd.attention_core_forward(q_scaled, qhat, c["kv_proj"], c["q_pose"], c["kv_pose"], K,
                                                       **big_sel)
            small = attention_fwd.attention_core_forward(q_scaled[-1:], qhat[-1:], c["kv_small"], c["q_pose_small"],
                                                         c["pose_small"], K, **small_sel)
        z, sigma, lse, kept, idx, masked = big
        for what, a, b in zip(("z", "sigma", "lse", "kept"), big[:4], small[:4]):
            assert not torch.isnan(a).any(), \
                f"{what}: NaN, a row other than the selected ones was read or an output left unwritten {msg}"
            assert torch.equal(a[-1:], b), f"{what} of the last batch element differs from the run on its rows {msg}"
        assert torch.isfinite(z).all(), msg
        assert torch.all(z[:-1] == 0) and torch.all(sigma[:-1] == 0), f"elements with no neighbour must give 0 {msg}"
        assert torch.all(lse[:-1] == -float("inf")), msg
        if one_launch:  # the kernel's own selection: the small run's, mapped back to rows of kv_proj
            assert torch.equal(masked[-1:], small[5]), msg
            keep = ~small[5]
            assert torch.equal(idx[-1:][keep], c["uniq"][small[4]][keep]), f"selected rows {msg}"
            assert bool(masked[:-1].all()), f"an element with no valid key selected one {msg}"


def test_forward_small_shape(monkeypatch):
    """The logic of the big checks below on small buffers, every kernel path (runs in CI)."""
    seed = fresh_seed()
    gen = torch.Generator().manual_seed(seed)
    for batch, N in ((1, 700), (3, 700)):
        c = far_rows_case(gen, N, M, K, 2 * D, DTYPE, device=DEVICE, batch=batch)
        _check_forward(c, batch, FORWARD_PATHS, gen, monkeypatch, f"batch={batch} N={N} seed={seed}")


def test_forward_offsets_past_int32_range(monkeypatch):
    """Both layouts past 2**31 elements, the kernels fed a selection (on the CPU) and the one-launch
    selection too (CUDA). Mutation checks: loading the neighbour index as int32, or the batch index
    as int32, makes this fail (CPU: segfault)."""
    seed = fresh_seed()
    gen = torch.Generator().manual_seed(seed)
    paths = [p for p in FORWARD_PATHS if DEVICE == "cuda" or not p[3]]
    for layout, (batch, N) in (("rows", (1, rows_layout_n())), ("batch", batch_layout())):
        c = far_rows_case(gen, N, M, K, 2 * D, DTYPE, device=DEVICE, batch=batch)
        last_row = (batch - 1) * N + int(c["idx"][-1].max())
        assert last_row * 2 * D > 2**31, "the case must cross 2**31 elements"
        _check_forward(c, batch, paths, gen, monkeypatch, f"{layout} batch={batch} N={N} seed={seed}")
        del c


def _check_backward(c, batch, deterministic_modes, gen, label):
    """dq and dqhat bit for bit against the run on the gathered rows; the gathered rows of dkv_proj
    bit for bit (deterministic) or within 1e-3 (atomics: summation order, fp16 output); every other
    row, and every gradient of an element with no neighbour, exactly 0."""
    for name, G in (("heads_G1", 1), ("tensor_core_G6", 6)):
        q_scaled = torch.randn(batch, M, G, D, generator=gen).to(DTYPE).to(DEVICE)
        qhat = torch.randn(batch, M, G, H, D_RPE, generator=gen).to(DTYPE).to(DEVICE)
        fwd_small = attention_fwd.attention_core_forward(
            q_scaled[-1:], qhat[-1:], c["kv_small"], c["q_pose_small"], c["pose_small"], K,
            knn=(c["idx_small"], c["masked_small"]))[:4]
        # the big forward's outputs: the small run's for the last element, "no neighbour" elsewhere
        z, sigma, lse, kept = [torch.cat([torch.full((batch - 1,) + t.shape[1:], fill, dtype=t.dtype,
                                                     device=t.device), t])
                               for t, fill in zip(fwd_small, (0.0, 0.0, -float("inf"), 0.0))]
        dz, dsigma, dkept = [torch.randn(t.shape, generator=gen).to(DEVICE) for t in (z, sigma, kept)]
        for deterministic in deterministic_modes:
            msg = f"[{label} {name} deterministic={deterministic}]"

            def run(last_only, kv, pose, index, masked):
                sl = slice(-1, None) if last_only else slice(None)
                return attention_bwd.attention_core_backward(
                    q_scaled[sl], qhat[sl], kv, c["q_pose"][sl], pose, index, masked, lse[sl], z[sl], sigma[sl],
                    kept[sl], dz[sl], dsigma[sl], None, dkept[sl], deterministic=deterministic)

            dq_b, dqhat_b, dkv_b = run(False, c["kv_proj"], c["kv_pose"], c["idx"], c["masked"])
            dq_s, dqhat_s, dkv_s = run(True, c["kv_small"], c["pose_small"], c["idx_small"], c["masked_small"])
            for what, big, small in (("dq", dq_b[-1:], dq_s), ("dqhat", dqhat_b[-1:], dqhat_s)):
                # NaN fails torch.equal whatever else holds: say first whether and where it is
                bad = ~torch.isfinite(small)
                assert not bad.any(), (f"{what} of the small run not finite at {bad.nonzero()[:4].tolist()} "
                                       f"([m, g, ...]; {int(bad.sum())} of {small.numel()}, "
                                       f"max |finite| {small[~bad].abs().max().item():.3g}) {msg}")
                assert torch.equal(big, small), f"{what} {msg}"
            assert not dq_b[:-1].any() and not dqhat_b[:-1].any(), f"no-neighbour elements' dq must be 0 {msg}"
            rows = dkv_b[-1:, c["uniq"]]
            if deterministic:
                assert torch.equal(rows, dkv_s), f"dkv_proj of the gathered rows {msg}"
            else:
                assert rel_err(rows, dkv_s) <= 1e-3, f"dkv_proj of the gathered rows {msg}"
            dkv_b[-1:, c["uniq"]] = 0
            assert not dkv_b.any(), f"dkv_proj rows no query chose are not 0 {msg}"
            del dkv_b, rows


def test_backward_small_shape():
    """The logic of the CUDA check below on small buffers, both scatters (runs in CI)."""
    seed = fresh_seed()
    gen = torch.Generator().manual_seed(seed)
    batch, N = 3, 700
    c = far_rows_case(gen, N, M, K, 2 * D, DTYPE, device=DEVICE, batch=batch)
    _check_backward(c, batch, (False, True), gen, f"batch={batch} N={N} seed={seed}")


@cuda_only
def test_backward_offsets_past_int32_range():
    """The gathers and the dkv_proj scatters (atomic and deterministic) of the backward, both
    layouts past 2**31 elements (~17 GB each)."""
    seed = fresh_seed()
    gen = torch.Generator().manual_seed(seed)
    for layout, (batch, N) in (("rows", (1, rows_layout_n())), ("batch", batch_layout())):
        c = far_rows_case(gen, N, M, K, 2 * D, DTYPE, device=DEVICE, batch=batch)
        _check_backward(c, batch, (False, True), gen, f"{layout} batch={batch} N={N} seed={seed}")
        del c
        torch.cuda.empty_cache()
