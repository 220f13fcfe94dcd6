"""Installs the Triton interpreter memo (tests/triton_interpreter_memo.py) and its bf16 rounding
fix (tests/triton_interpreter_rounding.py) in a Python process
started with this folder on PYTHONPATH: the tests that run our scripts as subprocesses (which
start their own subprocesses) use it, as the in-process tests do through conftest.py. It
shadows any other sitecustomize only in those test subprocesses."""

import sys
from pathlib import Path

_tests = str(Path(__file__).resolve().parents[1])
sys.path.insert(0, _tests)
try:
    import triton_interpreter_memo
    import triton_interpreter_rounding

    triton_interpreter_memo.install()
    triton_interpreter_rounding.install()
finally:
    sys.path.remove(_tests)
