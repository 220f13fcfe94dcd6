"""The tensor-core kernels (HPTR's anchor decoder, G = 6) compile for the H100 (sm_90) at HPTR's
shapes, every such call finds a variant whose shared memory one program may have there, and no
tensor-core path compiles a dot of the shape Triton 3.6 gets wrong there (16-bit, K = 16, kWidth 8).

CI has no GPU and its kernel tests run through the interpreter, which never compiles. Triton
lowers a kernel to a cubin with its bundled ptxas without a GPU; benchmarks/compile_report.py
drives the real launchers that way (fixed configs, KNARPE_AUTOTUNE=0) and emulates the loader's
shared-memory check, so a launcher's fallback runs as it would on the card. This caught the G = 6
fp32 backward's 400 KiB block-diagonal 3xTF32 variant (the H100 allows 227 KiB).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton")

from knarpe_kernels.triton import attention_fwd  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def run_compile_report(tmp_path, *args):
    """``benchmarks/compile_report.py --arch 90 ARGS`` in a child process, without the interpreter
    and with its own Triton cache (compile, never reuse another run's cubins): (the finished
    process, the records of its JSON report, or None if it wrote none)."""
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["TRITON_CACHE_DIR"] = str(tmp_path / "triton-cache")
    out = tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "compile_report.py"), "--arch", "90", *args, "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    return proc, (json.loads(out.read_text())["records"] if out.exists() else None)

# (id, --only filter): two processes, so that xdist workers share the compiling. The fit tests
# take only the fp32 G = 6 paths, whose shared memory is near the limit (129-417 KiB; bf16 needs
# 62-152 KiB, the knn and G = 1 heads kernels 4-32 KiB): the full report (`python benchmarks/compile_report.py`,
# every path, dtype and autotune config) takes ~3 min, too long for CI on two cores.
GROUPS = [
    ("G6_forward", "fwd tensor-core G=6,fwd compact G=6"),
    ("G6_backward", "bwd tensor-core G=6,bwd compact G=6,bwd block G=6"),
]


@pytest.mark.parametrize("group,only", GROUPS, ids=[g for g, _ in GROUPS])
def test_hptr_calls_compile_and_fit_sm90(group, only, tmp_path):
    proc, records = run_compile_report(tmp_path, "--fixed", "--dtypes", "fp32", "--only", only)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    labels = {r["variant"] for r in records}
    assert labels, proc.stdout
    for label in labels:
        mine = [r for r in records if r["variant"] == label]
        assert not any(r["error"] for r in mine), f"{label}: {[r['error'] for r in mine if r['error']]}"
        # each launch's last compiled variant is the one that ran: it must fit
        assert mine[-1]["fits"], f"{label}: {mine[-1]['shared_bytes']} B of shared memory"
        assert all(r["registers"] and r["registers"] <= 255 for r in mine), label
    # v14: the fp32 logits dots run over a few columns at a time (attention_fwd.chunked_row_dots;
    # 16 since v35); over all 256 at once ptxas kept 32 registers and a 5-18 KB stack in every
    # such variant. The G = 6 forward's bound is 128 B since v37 (one pipeline stage: 16 -> 128 B of
    # stack on sm_90, and 5.5 % faster on the H100, session 50)
    fp32 = [r for r in records if r["variant"].endswith("fp32") and r["constexprs"].get("DOT_PRECISION") == "ieee"]
    chunk = attention_fwd.FMA_DOT_CHUNK
    assert fp32 and all(r["constexprs"]["DOT_CHUNK"] == chunk for r in fp32), label
    for r in fp32:
        assert r["stack_bytes"] <= (128 if group == "G6_forward" else 512), (r["variant"], r["stack_bytes"])
    if group == "G6_backward":
        # v38: the fp32 G = 6 backward runs the compact layout first, and it fits at once (46 KiB,
        # no spill); its fallback, the block-diagonal layout, fits too with "ieee" fp32 dots (v10;
        # with 3xTF32, v5-v9, it needed 400 KiB). The order itself: test_triton_backward.py's
        # test_backward_variant_order
        def ran(name):
            return [(r["constexprs"]["COMPACT"], r["constexprs"]["DOT_PRECISION"], r["fits"])
                    for r in records if r["variant"] == name]
        assert ran("bwd tensor-core G=6 k=360 fp32") == [(True, "ieee", True)]
        assert ran("bwd block G=6 k=360 fp32") == [(False, "ieee", True)]
        # v38's reason: the compact kernel keeps everything in registers (block-diagonal: 432 B)
        compact = [r for r in records if r["variant"] == "bwd tensor-core G=6 k=360 fp32"]
        assert all(r["stack_bytes"] == 0 for r in compact), [(r["registers"], r["stack_bytes"]) for r in compact]


def test_no_dot_of_the_miscompiled_shape_sm90(tmp_path):
    """No 16-bit tensor-core dot with K < 32 whose operand has kWidth 8 (compile_report's
    ``miscompiled``): Triton 3.6 gets that dot wrong on sm_90 (the H200, session 26: d_rpe = 16 gave
    rel err 0.67-1.0 in fp16 and bf16; v2 on the H100: bf16 BLOCK_K = 16). The shape that made it,
    16 encoding columns, here with d_head = 16 too (its k/v dots are 16 deep but keep kWidth 4,
    and were right on the H200); every tensor-core path, forward and backward (the one-launch
    forward runs the same attention loop after its selection: left out for CI time). bf16 only:
    fp16 compiles to the same TTGIR but for the element type (perf-notes, session 25)."""
    proc, records = run_compile_report(
        tmp_path, "--fixed", "--dtypes", "bf16", "--shape", "64,4,16",
        "--only", "fwd tensor-core,fwd compact,bwd tensor-core,bwd compact,fwd value epilogue")
    assert records is not None, proc.stdout[-4000:] + proc.stderr[-4000:]
    compiled = [r for r in records if not r["error"]]
    dot_kernels = ("_knarpe_fwd_kernel", "_bwd_query_kernel", "_value_epilogue_kernel")
    assert {r["kernel"] for r in compiled} >= set(dot_kernels), proc.stdout[-4000:]
    assert all(r["dots"] for r in compiled if r["kernel"] in dot_kernels)
    bad = {r["variant"]: r["miscompiled_dots"] for r in compiled if r["miscompiled_dots"]}
    assert not bad, bad
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]


def test_heads_kernels_evaluate_each_encoding_element_once_sm90(tmp_path):
    """The G = 1 heads kernels (HPTR's 8 enhance layers of the streaming step), forward and
    backward with and without dropout (and the forward reading shared projection rows), at
    HPTR's shape, bf16: no local memory, and each
    encoding angle of a neighbour chunk evaluated by one thread (``compile_report.main_loop``).
    v12 had libdevice's sinf / cosf (a 32 B Payne-Hanek frame, 6369 loop instructions per
    8-neighbour chunk in bf16) in a layout where 4 lanes computed each element; v13: 1426."""
    proc, records = run_compile_report(tmp_path, "--fixed", "--dtypes", "bf16", "--only", "fwd heads,bwd heads")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    heads = [r for r in records if "heads" in r["kernel"]]
    # plain, dropout, shared rows (fwd: self-attention's [q | q-hat | k v]), deterministic (bwd)
    assert len(heads) == 6, [r["variant"] for r in heads]
    # (fp32, not compiled here for CI time: the same layouts, 72-96 B spilled at 4 warps). A frame
    # of 8-16 B is ptxas trading a spilled register for occupancy (v21's forward with dropout at
    # (8, 4): 168 registers, 3 programs an SM, 8 B); libdevice's sin / cos frame was 32 B
    for r in heads:
        assert r["stack_bytes"] <= 16 and r["local_bytes"] == 0, f"{r['variant']}: {r['stack_bytes']} B of stack"
        assert r["loop_angles"] == r["ideal_angles"], (
            f"{r['variant']}: {r['loop_angles']} angles per thread per chunk, {r['ideal_angles']} needed")


def test_forward_heads_small_configs_keep_sigma_in_registers_sm90(tmp_path):
    """The forward heads kernel's one- and two-warp autotune configs (BLOCK_K = 2 on one warp is
    the backward's fastest intra-map config) compile without spills, plain and with dropout, bf16.
    Until v21 the sigma accumulator, carried as [d_rpe, H], took the layout of the online
    softmax's rescale factor: every thread held all d_rpe rows of its head, 8 lanes the same copy,
    and (2, 1) compiled to 72 registers + 1480 B of spills (552 us intra-map on the H100, against
    76 us at (4, 2)); as [1, d_rpe, H] it keeps its product's layout."""
    proc, records = run_compile_report(tmp_path, "--dtypes", "bf16", "--only", "fwd heads G=1 k=36")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    records = [r for r in records if r["kernel"] == "_knarpe_fwd_heads_kernel"
               and "shared rows" not in r["variant"]]  # (the same loop, reading [q | q-hat | k v] rows)
    small = [r for r in records if (r["constexprs"]["BLOCK_K"], r["num_warps"]) in ((2, 1), (4, 2))]
    assert {(r["variant"], r["constexprs"]["BLOCK_K"]) for r in small} == {
        (v, bk) for v in ("fwd heads G=1 k=36 bf16", "fwd heads G=1 k=36 dropout bf16") for bk in (2, 4)}, (
        [(r["variant"], r["constexprs"]["BLOCK_K"], r["num_warps"]) for r in records])
    for r in small:
        where = f"{r['variant']} BLOCK_K={r['constexprs']['BLOCK_K']} warps={r['num_warps']}"
        assert r["stack_bytes"] == 0, f"{where}: {r['stack_bytes']} B of stack ({r['registers']} registers)"
        assert r["loop_angles"] == r["ideal_angles"], where


def test_tensor_core_kernels_evaluate_each_encoding_element_once_sm90(tmp_path):
    """The G = 6 tensor-core kernels (HPTR's anchor decoder), forward and backward, bf16 at HPTR's
    shape: each encoding angle of a neighbour chunk evaluated by one thread. The encoding tile
    feeds two dot operand layouts (rho^T for the logits, rho for sigma / dq-hat); until v22
    Triton 3.6 recomputed the whole chain for each (x3 on 8 warps: forward 3907 loop
    instructions per chunk, backward 4999); ``attention_fwd.computed_once`` makes it convert one
    tile instead (2866 and 3836)."""
    proc, records = run_compile_report(
        tmp_path, "--fixed", "--dtypes", "bf16",
        "--only", "fwd tensor-core G=6,fwd compact G=6,bwd tensor-core G=6,bwd compact G=6")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    records = [r for r in records if r["kernel"] in ("_knarpe_fwd_kernel", "_bwd_query_kernel")]
    assert {r["kernel"] for r in records} == {"_knarpe_fwd_kernel", "_bwd_query_kernel"}, [r["variant"] for r in records]
    for r in records:
        assert r["loop_angles"] == r["ideal_angles"], (
            f"{r['variant']} (warps {r['num_warps']}): {r['loop_angles']} angles per thread per chunk, "
            f"{r['ideal_angles']} needed")


def test_fp64_poses_and_absorbed_forwards_compile_sm90(tmp_path):
    """The tensor-core forward with fp32 features and fp64 poses (one launch at G = 1, G = 6, and
    v33's absorbed calls: G H rows of width D, one head, k and v one tensor) compiles for sm_90
    and fits (the full report's "fp64 poses" and "absorbed" calls add the heads kernels, the KNN
    and the backwards: ~80 s, too long for CI).
    Session 48's card run found the tensor-core forward with "ieee" dots failing to compile at
    BLOCK_K = 16 with fp64 poses ("PassManager::run failed", TritonGPURemoveLayoutConversions);
    its launches now take BLOCK_K = 32 there (``attention_fwd.fp64_geometry_block_k``). The fp64
    sin / cos are libdevice's (a Payne-Hanek frame): their stacks are not bounded here."""
    proc, records = run_compile_report(tmp_path, "--fixed", "--dtypes", "fp32", "--only",
                                       "fp64 poses one-launch,fp64 poses tensor-core fwd,absorbed fwd")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    labels = {r["variant"] for r in records}
    assert len(labels) == 4, sorted(labels)
    for r in records:
        assert not r["error"], f"{r['variant']}: {r['error']}"
        assert r["fits"], f"{r['variant']}: {r['shared_bytes']} B of shared memory"
    fp64_ieee = [r for r in records if "fp64 poses" in r["variant"] and r["kernel"] == "_knarpe_fwd_kernel"]
    assert fp64_ieee and all(r["constexprs"]["BLOCK_K"] == 32 for r in fp64_ieee), [
        (r["variant"], r["constexprs"]["BLOCK_K"]) for r in fp64_ieee]
