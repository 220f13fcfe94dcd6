"""The bf16 rounding fix of tests/conftest.py (triton_interpreter_rounding.py): interpreted
kernels convert fp32 to bf16 with torch's bits (round to nearest even), by ``.to``, by a store
through a bf16 pointer and with ``fp_downcast_rounding="rtne"``; an explicit round-toward-zero
still truncates."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

pytest.importorskip("triton")

import triton  # noqa: E402
import triton.language as tl  # noqa: E402

import triton_interpreter_rounding as rounding  # noqa: E402
from helpers import fresh_seed, generator  # noqa: E402

pytestmark = pytest.mark.skipif(os.environ.get("TRITON_INTERPRET") != "1" or not rounding.installed(),
                                reason="needs TRITON_INTERPRET=1 and the rounding fix installed")


@triton.jit
def _casts_kernel(x_ptr, to_ptr, rtne_ptr, store_ptr, rtz_ptr, N, BLOCK: tl.constexpr):
    i = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    ok = i < N
    x = tl.load(x_ptr + i, mask=ok)
    tl.store(to_ptr + i, x.to(tl.bfloat16), mask=ok)
    tl.store(rtne_ptr + i, x.to(tl.bfloat16, fp_downcast_rounding="rtne"), mask=ok)
    tl.store(store_ptr + i, x, mask=ok)  # the store converts
    tl.store(rtz_ptr + i, x.to(tl.bfloat16, fp_downcast_rounding="rtz"), mask=ok)


def _special_values() -> torch.Tensor:
    one_ulp = 2.0 ** -7  # bf16's unit in the last place at 1
    f32 = torch.finfo(torch.float32)
    ties_and_near = [1 + one_ulp / 2, 1 + 3 * one_ulp / 2, 1 + one_ulp / 2 + 2 ** -23, 1 + one_ulp / 2 - 2 ** -23,
                     -(1 + one_ulp / 2), -(1 + 3 * one_ulp / 2)]
    extremes = [f32.max, -f32.max, 3.3895e38, f32.tiny, f32.tiny / 3, -f32.tiny / 5, 1e-45, 0.0, -0.0,
                float("inf"), float("-inf")]
    return torch.tensor(ties_and_near + extremes, dtype=torch.float32)


def _run(x: torch.Tensor):
    outs = [torch.full_like(x, float("nan"), dtype=torch.bfloat16) for _ in range(4)]
    _casts_kernel[(triton.cdiv(x.numel(), 256),)](x, *outs, x.numel(), BLOCK=256)
    return outs


def _bits(t: torch.Tensor) -> np.ndarray:
    return t.view(torch.int16).numpy().view(np.uint16)


def test_fp32_to_bf16_rounds_like_torch():
    seed = fresh_seed()
    g = generator(seed)
    scales = torch.exp2(torch.randint(-130, 128, (3000,), generator=g).float())
    x = torch.cat([_special_values(), torch.randn(3000, generator=g) * scales, torch.randn(1000, generator=g)])
    want = _bits(x.bfloat16())
    for name, got in zip(("to", "rtne", "store"), _run(x)[:3]):
        differ = np.flatnonzero(_bits(got) != want)
        assert differ.size == 0, f"{name}: {differ.size} values differ, e.g. {x[differ[:4]].tolist()} (seed {seed})"


def test_nan_stays_nan_and_rtz_still_truncates():
    seed = fresh_seed()
    x = torch.cat([torch.tensor([float("nan"), -float("nan")]), torch.randn(500, generator=generator(seed))])
    to, rtne, store, rtz = _run(x)
    for got in (to, rtne, store):
        assert got[:2].isnan().all() and not got[2:].isnan().any()
    truncated = (x[2:].view(torch.int32).numpy().view(np.uint32) >> 16).astype(np.uint16)
    assert np.array_equal(_bits(rtz[2:]), truncated), f"seed {seed}"


def test_bit_helper_matches_torch_on_every_exponent():
    seed = fresh_seed()
    g = generator(seed)
    bits = torch.randint(0, 2 ** 31 - 1, (20000,), generator=g, dtype=torch.int64)
    signs = torch.randint(0, 2, (20000,), generator=g, dtype=torch.int64) << 31
    x = torch.from_numpy((bits | signs).numpy().astype(np.uint32).view(np.float32))
    finite = torch.isfinite(x)
    got = rounding.fp32_to_bf16_bits(x.numpy())
    assert np.array_equal(got[finite.numpy()], _bits(x[finite].bfloat16())), f"seed {seed}"
    assert np.isnan(torch.from_numpy(got.view(np.int16)).view(torch.bfloat16)[~finite & x.isnan()].float().numpy()).all()
