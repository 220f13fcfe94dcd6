"""The native extension ``knarpe_kernels._C`` (C++ CPU kernels, CUDA C++ where it beats Triton).

It is optional: the package installs and works without a compiler. This module never fails
at import; a backend that needs the extension says why it cannot run (see ``why_not``), and a
direct call to a missing kernel raises with the fix.
"""

from __future__ import annotations

import importlib
from typing import Optional

from .dispatch import _constant_when_traced, _module_found

_FIX = ("the native extension knarpe_kernels._C is not built: reinstall from source with a C++ "
        "compiler (pip install --no-build-isolation -e .) or use backend='triton'/'reference'")


def load():
    try:
        return importlib.import_module("knarpe_kernels._C")
    except ImportError as exc:
        raise RuntimeError(_FIX) from exc


@_constant_when_traced
def _built() -> bool:
    """Whether knarpe_kernels._C exists; looked up once. Marked constant: Dynamo in torch 2.11
    cannot trace importlib.util.find_spec (later versions fold it to a constant)."""
    return _module_found("knarpe_kernels._C")


def why_not(call) -> Optional[str]:
    if not _built():
        return "no native kernels yet (csrc/ holds the plan; knarpe_kernels._C is not built)"
    return "the native extension has no KNARPE attention kernel for this call yet"
