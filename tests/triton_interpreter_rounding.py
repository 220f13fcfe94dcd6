"""Test-suite fix for Triton 3.6's interpreter: fp32 -> bf16 conversions round to nearest even, as
on the GPU and in torch, instead of truncating.

Why: the interpreter converts fp32 to bf16 by dropping the low 16 bits (``_convert_float`` with no
rounding mode, for ``x.to(tl.bfloat16)`` and for a store of fp32 values through a bf16 pointer
alike; ``fp_downcast_rounding="rtne"`` does not reach it). Truncation doubles the mean error of
each conversion (measured on N(0, 1) values: mean relative error 2.8e-3 against 1.4e-3 for
torch's cast) and biases it toward zero, so a kernel with a few bf16 roundings in a row shows an
error on the CPU that the compiled kernel does not have: the 16-bit value epilogue
(``_value_epilogue_kernel``, sigma and z + W^v sigma rounded) gave rel err up to 1.06e-2 against
the float64 reference in CI (bound 1e-2); with rounding to nearest the same tiny case gives 3-4e-3,
as the reference backend under autocast does (and as the GPU runs of the real shapes did). The compiled kernels' ``cvt.rn.bf16.f32`` rounds to nearest
even; with this fix CI's bf16 numbers are the GPU's kind of numbers.

What changes: only fp32 -> bf16 conversions in interpreted kernels (``cast_impl`` and
``create_fp_to_fp`` of ``InterpreterBuilder``), which now give torch's bits exactly (NaN ->
0x7FC0 with the sign kept, overflow to inf, subnormals rounded): tests/test_interpreter_rounding.py
compares them with ``torch.Tensor.bfloat16`` on ties, extremes and random values of every exponent. An explicit round-toward-zero request keeps the interpreter's truncation.
Nothing else in the interpreter is touched.

Installed next to the memo (tests/conftest.py for the in-process tests,
tests/interpreter_memo_site/sitecustomize.py for the scripts the tests start as subprocesses).
``KNARPE_PLAIN_INTERPRETER=1`` leaves the interpreter as Triton ships it; where Triton's internals
differ from 3.6's (the pinned version), nothing is installed.
"""

from __future__ import annotations

import os
from typing import Callable, Optional, Tuple

import numpy as np

_installed: Optional[Tuple[Callable, Callable]] = None  # the originals, while installed


def _builder():
    try:
        import triton.language as tl
        import triton.runtime.interpreter as interp
    except ImportError:
        return None, None, None
    builder = getattr(interp, "InterpreterBuilder", None)
    if builder is None or not all(hasattr(builder, n) for n in ("cast_impl", "create_fp_to_fp")) \
            or not hasattr(interp, "TensorHandle"):
        return None, None, None
    return interp, builder, tl


def fp32_to_bf16_bits(values: np.ndarray) -> np.ndarray:
    """The bf16 bit patterns (uint16) of fp32 ``values`` rounded to nearest, ties to even: torch's
    ``c10::round_to_nearest_even``."""
    f = np.ascontiguousarray(values, dtype=np.float32)
    bits = f.view(np.uint32).astype(np.uint64)
    rounded = ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype(np.uint16)
    quiet_nan = (((bits >> 16) & 0x8000) | 0x7FC0).astype(np.uint16)
    return np.where(np.isnan(f), quiet_nan, rounded)


def install() -> bool:
    """Install the fix (idempotent). Returns whether it is installed."""
    global _installed
    if _installed is not None:
        return True
    if os.environ.get("KNARPE_PLAIN_INTERPRETER") == "1":
        return False
    interp, builder, tl = _builder()
    if interp is None:
        return False
    from triton._C.libtriton import ir

    cast_impl, fp_to_fp = builder.cast_impl, builder.create_fp_to_fp

    def fp32_to_bf16(src, dst_type):
        return src.dtype.scalar == tl.float32 and dst_type.scalar == tl.bfloat16

    def rounding_cast_impl(self, src, dst_type):
        if fp32_to_bf16(src, dst_type):
            return interp.TensorHandle(fp32_to_bf16_bits(src.data), dst_type.scalar)
        return cast_impl(self, src, dst_type)

    def rounding_fp_to_fp(self, src, dst_type, rounding_mode):
        if fp32_to_bf16(src, dst_type) and rounding_mode != ir.ROUNDING_MODE.RTZ:
            return interp.TensorHandle(fp32_to_bf16_bits(src.data), dst_type.scalar)
        return fp_to_fp(self, src, dst_type, rounding_mode)

    builder.cast_impl = rounding_cast_impl
    builder.create_fp_to_fp = rounding_fp_to_fp
    # the lambdas bound at class creation (create_fp_trunc = lambda self, ...: self.cast_impl(...))
    # look cast_impl up on the instance, so they follow the patch
    _installed = (cast_impl, fp_to_fp)
    return True


def uninstall() -> None:
    """Put the interpreter back as Triton ships it."""
    global _installed
    if _installed is None:
        return
    _, builder, _ = _builder()
    builder.cast_impl, builder.create_fp_to_fp = _installed
    _installed = None


def installed() -> bool:
    return _installed is not None
