"""Suite-wide set-up: the Triton interpreter memo (see triton_interpreter_memo.py for why it is
safe), announced in pytest's header; failure messages printed as they happen on request."""

import os

import triton_interpreter_memo


def pytest_configure(config):
    triton_interpreter_memo.install()


def pytest_report_header(config):
    state = "on" if triton_interpreter_memo.installed() else "off (KNARPE_PLAIN_INTERPRETER=1 or another Triton)"
    return f"knarpe: Triton interpreter memo {state}"


def pytest_runtest_logreport(report):
    """KNARPE_REPORT_FAILURES_NOW=1 (gpu_check's gputests phase): print each failure's message as
    it happens, so a run the phase stops at its time share still says why tests failed."""
    if report.failed and os.environ.get("KNARPE_REPORT_FAILURES_NOW") == "1":
        crash = getattr(report.longrepr, "reprcrash", None)
        message = crash.message if crash is not None else (str(report.longrepr).strip().splitlines() or [""])[-1]
        where = f"{crash.path}:{crash.lineno}" if crash is not None else ""
        flat = " ".join(message.split())[:600]
        print(f"\nKNARPE-FAILURE {report.nodeid} ({report.when}) {where}: {flat}", flush=True)
