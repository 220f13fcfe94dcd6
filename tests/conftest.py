"""Suite-wide set-up: TRITON_INTERPRET's default, the Triton interpreter memo (see
triton_interpreter_memo.py for why it is safe) and its bf16 rounding fix (see
triton_interpreter_rounding.py: fp32 -> bf16 rounds to nearest even, as on the GPU), both
announced in pytest's header; failure messages printed as they happen on request."""

import os

import torch

import triton_interpreter_memo
import triton_interpreter_rounding

# Where TRITON_INTERPRET is unset: the compiled kernels on a machine with a CUDA GPU, the
# interpreter (CPU tensors) elsewhere. The kernel test modules default it to 1 when run alone;
# without this, a plain `pytest` on a GPU machine would feed CUDA tensors to the interpreter.
os.environ.setdefault("TRITON_INTERPRET", "0" if torch.cuda.is_available() else "1")


def pytest_configure(config):
    triton_interpreter_memo.install()
    triton_interpreter_rounding.install()


def pytest_report_header(config):
    state = "on" if triton_interpreter_memo.installed() else "off (KNARPE_PLAIN_INTERPRETER=1 or another Triton)"
    rounding = ("to nearest even" if triton_interpreter_rounding.installed()
                else "Triton's own (KNARPE_PLAIN_INTERPRETER=1 or another Triton)")
    return f"knarpe: Triton interpreter memo {state}; interpreter fp32 -> bf16 rounding {rounding}"


def pytest_runtest_logreport(report):
    """KNARPE_REPORT_FAILURES_NOW=1 (gpu_check's gputests phase): print each failure's message as
    it happens, so a run the phase stops at its time share still says why tests failed."""
    if report.failed and os.environ.get("KNARPE_REPORT_FAILURES_NOW") == "1":
        crash = getattr(report.longrepr, "reprcrash", None)
        message = crash.message if crash is not None else (str(report.longrepr).strip().splitlines() or [""])[-1]
        where = f"{crash.path}:{crash.lineno}" if crash is not None else ""
        flat = " ".join(message.split())[:600]
        print(f"\nKNARPE-FAILURE {report.nodeid} ({report.when}) {where}: {flat}", flush=True)
