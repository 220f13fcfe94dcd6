"""Every kernel compiles for the H100 (sm_90) at HPTR's shapes, and every HPTR call finds a
variant whose shared memory one program may have there.

CI has no GPU and its kernel tests run through the interpreter, which never compiles. Triton
lowers a kernel to a cubin with its bundled ptxas without a GPU; benchmarks/compile_report.py
drives the real launchers that way (fixed configs, KNARPE_AUTOTUNE=0) and emulates the loader's
shared-memory check, so a launcher's fallback runs as it would on the card. This caught the G = 6
fp32 backward's 400 KiB block-diagonal variant (the H100 allows 227 KiB).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton")

ROOT = Path(__file__).resolve().parents[1]

# (id, --only filter): three processes, so that xdist workers share the ~3 min of compiling
GROUPS = [
    ("knn_and_G1_forward", "knn,fwd heads,fwd tensor-core G=1,fwd one-launch G=1"),
    ("G6_forward", "fwd tensor-core G=6,fwd compact,fwd one-launch compact"),
    ("backward", "backward"),
]


@pytest.mark.parametrize("group,only", GROUPS, ids=[g for g, _ in GROUPS])
def test_hptr_calls_compile_and_fit_sm90(group, only, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["TRITON_CACHE_DIR"] = str(tmp_path / "triton-cache")  # compile, never reuse another run's cubins
    out = tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "compile_report.py"), "--arch", "90", "--fixed",
         "--only", only, "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    records = json.loads(out.read_text())["records"]
    labels = {r["variant"] for r in records}
    assert labels, proc.stdout
    for label in labels:
        mine = [r for r in records if r["variant"] == label]
        assert not any(r["error"] for r in mine), f"{label}: {[r['error'] for r in mine if r['error']]}"
        # each launch's last compiled variant is the one that ran: it must fit
        assert mine[-1]["fits"], f"{label}: {mine[-1]['shared_bytes']} B of shared memory"
        assert all(r["registers"] and r["registers"] <= 255 for r in mine), label
    if group == "backward":
        # the block-diagonal fp32 G = 6 backward does not fit; the compact variant runs instead
        g6 = [r for r in records if r["variant"] == "bwd tensor-core G=6 k=360 fp32"]
        assert [(r["constexprs"]["COMPACT"], r["fits"]) for r in g6] == [(False, False), (True, True)]
