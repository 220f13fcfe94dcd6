"""Test-suite speed-up for Triton 3.6's interpreter: no re-patching of triton.language on every
nested @triton.jit call.

Why: to run a kernel, the interpreter patches the language modules it sees (an
``inspect.getmembers`` walk over ``tl``, ``tl.tensor``, ``tl.math``, ...) once per launch, and
then again on every call of a @triton.jit helper inside the kernel. Our kernels call their
helpers thousands of times per launch, and those walks change nothing (every module they touch
was already patched in that launch), yet they are about a third of the interpreter's time: one
forward of the small HPTR test model on the Triton backend takes 22.7 s with them and 14.9 s
without, on the 2-core CI-class machine.

What changes: inside one launch, a nested helper call skips the patch only when every language
module in its globals was already patched during that launch. The launch's own patch, and the
first patch of any module a helper brings in (``tl.core`` for ``tl.min``), run unchanged, and the
launch still restores what it patched when it ends. The kernels, the numpy they run and their
outputs are exactly those of the plain interpreter: ``test_interpreter_memo_is_bitwise_neutral``
(tests/test_interpreter_memo.py) runs every kernel family both ways and compares bit for bit.

``tests/conftest.py`` installs it for the in-process tests, and
``tests/interpreter_memo_site/sitecustomize.py`` (put on PYTHONPATH by tests/test_gpu_check_cpu.py)
for the scripts the tests start as subprocesses. Set ``KNARPE_PLAIN_INTERPRETER=1`` to run the
suite on the untouched interpreter. Where Triton's internals differ from 3.6's (the pinned version), nothing
is installed and the suite just runs slower.
"""

from __future__ import annotations

import inspect
import os
from typing import Callable, Optional, Tuple

_installed: Optional[Tuple[Callable, Callable]] = None  # the originals, while installed


def _interpreter():
    try:
        import triton.language as tl
        import triton.runtime.interpreter as interp
    except ImportError:
        return None, None
    needed = ("_patch_lang", "GridExecutor", "_LangPatchScope")
    if not all(hasattr(interp, n) for n in needed) or not hasattr(tl, "core"):
        return None, None
    return interp, tl


def install() -> bool:
    """Install the memo (idempotent). Returns whether it is installed."""
    global _installed
    if _installed is not None:
        return True
    if os.environ.get("KNARPE_PLAIN_INTERPRETER") == "1":
        return False
    interp, tl = _interpreter()
    if interp is None:
        return False
    patch_lang, grid_call = interp._patch_lang, interp.GridExecutor.__call__
    lang_modules = (tl, tl.core)
    launch = {"depth": 0, "patched": set()}  # ids of the language modules patched in this launch

    def memo_patch_lang(fn):
        langs = {id(v) for v in fn.__globals__.values() if inspect.ismodule(v) and v in lang_modules}
        if launch["depth"] and langs and langs <= launch["patched"]:
            return interp._LangPatchScope()  # nothing to patch: every module is already patched
        scope = patch_lang(fn)
        if launch["depth"]:
            launch["patched"] |= langs
        return scope

    def memo_grid_call(self, *args, **kwargs):
        launch["depth"] += 1
        launch["patched"] = set()
        try:
            return grid_call(self, *args, **kwargs)
        finally:
            launch["depth"] -= 1

    interp._patch_lang = memo_patch_lang
    interp.GridExecutor.__call__ = memo_grid_call
    _installed = (patch_lang, grid_call)
    return True


def uninstall() -> None:
    """Put the interpreter back as Triton ships it."""
    global _installed
    if _installed is None:
        return
    interp, _ = _interpreter()
    interp._patch_lang, interp.GridExecutor.__call__ = _installed
    _installed = None


def installed() -> bool:
    return _installed is not None
