"""Suite-wide set-up: the Triton interpreter memo (see triton_interpreter_memo.py for why it is
safe), announced in pytest's header."""

import triton_interpreter_memo


def pytest_configure(config):
    triton_interpreter_memo.install()


def pytest_report_header(config):
    state = "on" if triton_interpreter_memo.installed() else "off (KNARPE_PLAIN_INTERPRETER=1 or another Triton)"
    return f"knarpe: Triton interpreter memo {state}"
