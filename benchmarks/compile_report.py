"""Compile every Triton kernel of knarpe_kernels for a GPU architecture on a machine without one,
and report what each compiled variant costs the SM: registers per thread, local memory (register
spills), shared memory, and whether it compiled at all.

    python benchmarks/compile_report.py                      # sm_90 (H100), every HPTR variant
    python benchmarks/compile_report.py --arch 90 --only forward --dtypes bf16 --out report.json

Why: the GPU is scarce, and the interpreter (CI) cannot show compiler refusals, spills or
occupancy. Triton lowers a kernel to a cubin with its bundled ptxas and needs no GPU for it; only
loading and launching do. This tool makes Triton's active driver report the target architecture,
turns every kernel launch into a compile-only "warm-up" (an autotuned kernel compiles each of its
configs, after the kernel's own pruning), drives the real launchers at HPTR's shapes (D = 256,
4 heads, d_rpe = 256) with CPU tensors, and reads the resources of each cubin with the bundled
``cuobjdump -res-usage``. No kernel runs; outputs of the launchers are garbage and unused.

Columns: registers per thread (255 is the most a thread can have); spills as the stack frame
ptxas gives each thread (cuobjdump's STACK; the fp32 kernels keep no local arrays, so any frame is
spilled registers; before v13 every one had 32 B, libdevice sinf / cosf's Payne-Hanek array)
and the number of spill instructions (STL/LDL) in the SASS; the shared memory a program asks
for; the programs that fit on one SM by registers (65536 per SM, allocated per warp in units of
256), shared memory (per SM, 1 KiB reserved per program) and the per-SM limits of warps and
programs, with the warps that makes; and the neighbour loop's instructions per chunk with how
many threads evaluate each encoding element ("encoding x1.0": once; ``main_loop``).

Must run without TRITON_INTERPRET=1 (the interpreter never compiles). It patches Triton
internals (JITFunction.run, Autotuner.run, the active driver) as they are in the pinned
triton==3.6.0, inside ``compile_only`` only.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
import triton
import triton.language as tl
from triton.backends.compiler import GPUTarget
from triton.runtime.autotuner import Autotuner
from triton.runtime.jit import JITFunction

from benchmarks.bench_ab import kernel_knobs

D, H, D_RPE = 256, 4, 256
REGISTERS_PER_SM = 65536
# per compute capability: (shared memory per SM, max warps per SM, max programs per SM, shared
# memory one program may have: what Triton checks when it loads a kernel)
SM_LIMITS = {80: (164 * 1024, 64, 32, 163 * 1024), 86: (100 * 1024, 48, 16, 99 * 1024),
             89: (100 * 1024, 48, 24, 99 * 1024), 90: (228 * 1024, 64, 32, 227 * 1024)}
SHARED_RESERVED_PER_PROGRAM = 1024


class CompileOnlyDriver:
    """Stands in for Triton's active driver: reports ``target`` as the current device's, so that
    JITFunction compiles for it; anything that would touch a device is never reached (launches
    are turned into warm-ups by ``compile_only``)."""

    def __init__(self, target: GPUTarget):
        self.target = target

    def get_current_target(self):
        return self.target

    def get_current_device(self):
        return 0

    def get_current_stream(self, device=None):
        return 0

    def get_active_torch_device(self):
        return torch.device("cpu")

    def __getattr__(self, name):
        raise RuntimeError(f"compile_report: the compile-only driver has no {name!r} (a kernel tried to run)")


@dataclasses.dataclass
class Compiled:
    kernel: str
    variant: str
    constexprs: Dict
    num_warps: int
    num_stages: int
    seconds: float
    error: Optional[str] = None
    registers: Optional[int] = None
    stack_bytes: Optional[int] = None  # per thread; > 0: spilled registers (no local arrays here)
    local_bytes: Optional[int] = None
    spill_instructions: Optional[int] = None  # STL + LDL in the SASS (static count)
    loop_instructions: Optional[int] = None  # the neighbour loop's body (static count; main_loop)
    loop_angles: Optional[int] = None  # encoding angles one thread evaluates per chunk
    ideal_angles: Optional[float] = None  # ... were each evaluated by one thread (ideal_angles)
    shared_bytes: Optional[int] = None  # what the launch asks for (Triton's dynamic shared memory)
    programs_per_sm: Optional[int] = None
    warps_per_sm: Optional[int] = None
    occupancy_limit: Optional[str] = None  # what bounds programs_per_sm
    fits: Optional[bool] = None  # shared memory within what one program may have (else not launched)
    # the kernel's mma.sync dots (from its TTGIR): "MxKxN dtype kWidth k" each; see miscompiled()
    dots: Optional[List[str]] = None
    miscompiled_dots: Optional[List[str]] = None


# A 16-bit MMA dot operand with kWidth = 8 (what Triton 3.6 gives an operand converted in
# registers, e.g. the encoding cast from fp32) and K = 16: compiled for sm_90, such dots gave wrong
# results on the H200 and the H100 (docs/perf-notes.md: v2's bf16 BLOCK_K = 16, session 26's d_rpe =
# 16). The kernels avoid the shape (BLOCK_K >= 32 on the tensor cores, encodings >= 32 wide); this
# flags any that comes back.
_DOT = re.compile(
    r"tt\.dot .*: tensor<(\d+)x(\d+)x(\w+), #ttg\.dot_op<\{opIdx = 0, parent = #(\w+)(?:, kWidth = (\d+))?\}>> \* "
    r"tensor<\d+x(\d+)x\w+, #ttg\.dot_op<\{opIdx = 1, parent = #\w+(?:, kWidth = (\d+))?\}>>")


def tensor_core_dots(ttgir: str) -> List[dict]:
    """The mma.sync dots of a kernel's TTGIR (``tt.dot`` with an ``nvidia_mma`` parent): dicts M, K,
    N, dtype, kwidth (of either operand, the larger). Hopper's wgmma dots (``ttng.warp_group_dot``,
    64-row tiles, operands in shared memory, no kWidth) are not listed; these kernels' dots have 16
    or 32 rows and compile to mma.sync (test_compile_sm90 asserts that some were found)."""
    dots = []
    for m in _DOT.finditer(ttgir):
        rows, depth, dtype, parent, kw_a, cols, kw_b = m.groups()
        if not parent.startswith("mma"):
            continue  # a blocked-layout (FMA) dot
        dots.append(dict(M=int(rows), K=int(depth), N=int(cols), dtype=dtype,
                         kwidth=max(int(kw_a or 0), int(kw_b or 0))))
    return dots


def miscompiled(dot: dict) -> bool:
    return dot["dtype"] in ("bf16", "f16") and dot["K"] < 32 and dot["kwidth"] >= 8


def _plain(value):
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, tl.dtype):
        return str(value)
    return None


def _cuobjdump(cubin: bytes, *flags: str) -> str:
    tool = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"
    with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
        f.write(cubin)
        f.flush()
        return subprocess.run([str(tool), *flags, f.name], check=True, capture_output=True, text=True).stdout


def resource_usage(cubin: bytes) -> Dict[str, int]:
    """REG, STACK, LOCAL and SHARED of the (one) function in ``cubin``, from cuobjdump; SPILL_OPS,
    the number of local-memory stores and loads in its SASS; and its main loop's LOOP_OPS and
    LOOP_ANGLES (``main_loop``)."""
    found = dict(re.findall(r"\b(REG|STACK|SHARED|LOCAL):(\d+)", _cuobjdump(cubin, "-res-usage")))
    usage = {key: int(value) for key, value in found.items()}
    sass = _cuobjdump(cubin, "-sass")
    usage["SPILL_OPS"] = len(re.findall(r"\b(?:STL|LDL)(?:\.\w+)*\s", sass))
    usage["LOOP_OPS"], usage["LOOP_ANGLES"] = main_loop(sass)
    return usage


_SASS_OP = re.compile(r"^\s*/\*([0-9a-f]{4,})\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_.]*)(.*)$")


def main_loop(sass: str):
    """(instructions, FRND instructions) of the widest loop in the SASS (the span of its longest
    backward branch): the attention kernels' neighbour loop, one BLOCK_K chunk per iteration. The
    encoding's sincos rounds each angle once (``attention_fwd.sincos``), so FRND counts the
    angles one thread evaluates per chunk; over ``ideal_angles`` it is how many threads compute
    each encoding element. (None, None) for a kernel without a loop."""
    ops = []
    for line in sass.splitlines():
        m = _SASS_OP.match(line)
        if m:
            ops.append((int(m.group(1), 16), m.group(2), m.group(3)))
    spans = []
    for offset, op, rest in ops:
        target = re.search(r"0x([0-9a-f]+)", rest) if op.startswith("BRA") else None
        if target and int(target.group(1), 16) < offset:
            spans.append((int(target.group(1), 16), offset))
    if not spans:
        return None, None
    lo, hi = max(spans, key=lambda span: span[1] - span[0])
    body = [op for offset, op, _ in ops if lo <= offset <= hi]
    return len(body), sum(op.startswith("FRND") for op in body)


def ideal_angles(constexprs: Dict, num_warps: int) -> Optional[float]:
    """Angles per thread per neighbour chunk when each is evaluated once: BLOCK_K x U_PAD over the
    program's threads (None for kernels without an encoding)."""
    if "U_PAD" not in constexprs or "BLOCK_K" not in constexprs:
        return None
    return constexprs["BLOCK_K"] * constexprs["U_PAD"] / (32 * num_warps)


def programs_per_sm(arch: int, registers: int, num_warps: int, shared: int):
    """(programs, warps, limiting resource) resident on one SM."""
    smem, max_warps, max_programs, _ = SM_LIMITS[arch]
    per_warp = -(-max(registers, 1) * 32 // 256) * 256
    bounds = {
        "registers": REGISTERS_PER_SM // (per_warp * num_warps),
        "shared memory": smem // (shared + SHARED_RESERVED_PER_PROGRAM),
        "warps": max_warps // num_warps,
        "programs": max_programs,
    }
    limit = min(bounds, key=bounds.get)
    return bounds[limit], bounds[limit] * num_warps, limit


@contextlib.contextmanager
def compile_only(target: GPUTarget, records: List[Compiled], variant: Callable[[], str]) -> Iterator[None]:
    """Within: every JITFunction launch compiles for ``target`` and returns; an autotuned kernel
    compiles each config its pruning keeps. Each compilation (or its error) is appended to
    ``records`` under the label ``variant()``."""
    import triton.runtime.interpreter as interpreter
    from triton.compiler.errors import CompilationError
    from triton.runtime import driver
    from triton.runtime.errors import OutOfResources

    import knarpe_kernels.triton.knn as knn_mod

    jit_run, tuner_run = JITFunction.run, Autotuner.run
    interpreted = knn_mod._interpreter_active

    def run(self, *args, grid, warmup, **kwargs):
        if "EXACT_D2" in kwargs:
            kwargs["EXACT_D2"] = True  # host code picks it from the tensors' device (CPU here)
        start = time.perf_counter()
        record = Compiled(kernel=self.fn.__name__, variant=variant(),
                          constexprs={k: _plain(v) for k, v in kwargs.items()
                                      if _plain(v) is not None and k not in ("num_warps", "num_stages", "debug")},
                          num_warps=kwargs.get("num_warps", 4), num_stages=kwargs.get("num_stages", 3), seconds=0.0)
        try:
            kernel = jit_run(self, *args, grid=grid, warmup=True, **kwargs)
        except (CompilationError, RuntimeError, subprocess.CalledProcessError) as exc:
            record.error = (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:300]
            kernel = None
        record.seconds = round(time.perf_counter() - start, 2)
        if kernel is not None:
            usage = resource_usage(kernel.asm["cubin"])
            record.registers = usage.get("REG")
            record.stack_bytes = usage.get("STACK", 0)
            record.local_bytes = usage.get("LOCAL", 0)
            record.spill_instructions = usage["SPILL_OPS"]
            record.loop_instructions, record.loop_angles = usage["LOOP_OPS"], usage["LOOP_ANGLES"]
            record.shared_bytes = kernel.metadata.shared
            record.num_warps, record.num_stages = kernel.metadata.num_warps, kernel.metadata.num_stages
            record.ideal_angles = ideal_angles(record.constexprs, record.num_warps)
            record.programs_per_sm, record.warps_per_sm, record.occupancy_limit = programs_per_sm(
                target.arch, record.registers or 0, record.num_warps, record.shared_bytes)
            record.fits = record.shared_bytes <= SM_LIMITS[target.arch][3]
            dots = [(f"{d['M']}x{d['K']}x{d['N']} {d['dtype']} kWidth {d['kwidth']}", miscompiled(d))
                    for d in tensor_core_dots(kernel.asm.get("ttgir", ""))]
            record.dots = [name for name, _ in dots]
            record.miscompiled_dots = [name for name, bad in dots if bad]
        records.append(record)
        if kernel is not None and not record.fits:
            # what loading it on such a GPU does: the launchers then try their next variant
            raise OutOfResources(record.shared_bytes, SM_LIMITS[target.arch][3], "shared memory")
        return kernel

    def tune(self, *args, **kwargs):
        # as Autotuner.run: a config that does not fit is timed as infinitely slow; when none
        # fits, the launch of the chosen one raises
        self.nargs = dict(zip(self.arg_names, args))
        configs = self.prune_configs(kwargs)
        self.nargs = None
        refused = None
        for config in configs:
            try:
                self.fn.run(*args, **kwargs, **config.all_kwargs())
            except OutOfResources as exc:
                refused = exc
        if refused is not None and all(not r.fits for r in records[-len(configs):]):
            raise refused

    previous = driver._active  # None without a GPU (reading .active would look for one)
    interpreted_cls = interpreter.InterpretedFunction
    driver.set_active(CompileOnlyDriver(target))
    JITFunction.run, Autotuner.run = run, tune
    # knn_select_triton refuses CPU tensors outside the interpreter; here they only feed the
    # compiler's specialisation (dtypes, 16-byte alignment)
    knn_mod._interpreter_active = lambda: True
    interpreter.InterpretedFunction = JITFunction
    try:
        yield
    finally:
        JITFunction.run, Autotuner.run = jit_run, tuner_run
        knn_mod._interpreter_active = interpreted
        interpreter.InterpretedFunction = interpreted_cls
        driver._active = previous


# --------------------------------------------------------------------------------------------
# what to compile: HPTR's calls (contract section 6)
# --------------------------------------------------------------------------------------------
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


@dataclasses.dataclass(frozen=True)
class Call:
    name: str
    group: str  # forward / backward / knn
    G: int
    k: int
    run: Callable  # (call, dtype) -> None


def _inputs(G: int, k: int, dtype, B: int = 1, M: int = 64, N: int = 1128, poses=torch.float32,
            absorbed: bool = False):
    """Launch inputs at HPTR's widths; ``poses`` fp64: the kernels' fp64 geometry (every pose
    load, relative pose and encoding in fp64). ``absorbed``: v33's shapes (absorbed.py): G H rows
    of width D and one head, kv the [B, N, D] key tokens (k and v alike)."""
    gen = torch.Generator().manual_seed(0)
    rows, heads, kv_width = (G * H, 1, D) if absorbed else (G, H, 2 * D)
    q = torch.randn(B, M, rows, D, generator=gen).to(dtype)
    qhat = torch.randn(B, M, rows, heads, D_RPE, generator=gen).to(dtype)
    kv = torch.randn(B, N, kv_width, generator=gen).to(dtype)
    q_pose, kv_pose = torch.randn(B, M, 3, generator=gen).to(poses), torch.randn(B, N, 3, generator=gen).to(poses)
    idx = torch.randint(0, N, (B, M, k), generator=gen)
    masked = torch.zeros(B, M, k, dtype=torch.bool)
    kv_invalid = torch.zeros(B, N, dtype=torch.bool)
    return q, qhat, kv, q_pose, kv_pose, (idx, masked), kv_invalid


def _shared_rows(q, qhat, kv):
    """q, q-hat and kv_proj as column ranges of one [B, M, G, D + H d_rpe + 2D] projection (16-bit
    inference self-attention: keys = queries, so N = M)."""
    B, M, G, _ = q.shape
    rows = torch.cat([q, qhat.flatten(-2), kv[:, :M, None].expand(B, M, G, 2 * D)], dim=-1)
    return rows[..., :D], rows[..., D:D + H * D_RPE].unflatten(-1, (H, D_RPE)), rows[:, :, 0, D + H * D_RPE:]


def _forward(*, fused: bool, heads: bool = True, compact: bool = False, dropout: float = 0.0,
             shared_rows: bool = False, poses=torch.float32, absorbed: bool = False):
    def run(call: Call, dtype):
        from knarpe_kernels.triton import attention_fwd

        q, qhat, kv, q_pose, kv_pose, knn, kv_invalid = _inputs(call.G, call.k, dtype, poses=poses,
                                                                absorbed=absorbed)
        if shared_rows:
            q, qhat, kv = _shared_rows(q, qhat, kv)
            kv_pose, kv_invalid = q_pose, kv_invalid[:, :q.shape[1]]
            knn = (knn[0] % q.shape[1], knn[1])
        limit = torch.full(q_pose.shape[:2], 1500.0)
        # COMPACT_16BIT_FORWARD follows ``compact``: a "block" row compiles the block-diagonal kernel
        # also where v39 runs compact first (the 16-bit G > 1 forward)
        with kernel_knobs(dict(HEADS_KERNEL=heads, COMPACT_HEADS=compact, COMPACT_16BIT_FORWARD=compact)):
            attention_fwd.attention_core_forward(
                q, qhat, kv, q_pose, kv_pose, call.k, knn=None if fused else knn,
                kv_invalid=kv_invalid if fused else None, dist_limit=limit if fused else None,
                dropout_p=dropout, fuse_selection=fused, shared_kv=absorbed)

    return run


def _backward(*, deterministic: bool, heads: bool = True, compact: bool = False, dropout: float = 0.0,
              poses=torch.float32, absorbed: bool = False, block: bool = False):
    """``block``: the block-diagonal layout also where v38 runs compact first (the fp32 G > 1
    backward; block-diagonal is its fallback there)."""
    def run(call: Call, dtype):
        from knarpe_kernels.triton import attention_bwd

        q, qhat, kv, q_pose, kv_pose, (idx, masked), _ = _inputs(call.G, call.k, dtype, poses=poses,
                                                                 absorbed=absorbed)
        B, M, G, _ = q.shape
        heads_ = qhat.shape[3]
        z, sigma = torch.zeros(B, M, G, D), torch.zeros(B, M, G, heads_, D_RPE)
        lse, kept = torch.zeros(B, M, G, heads_), torch.ones(B, M, G, heads_)
        knobs = dict(HEADS_KERNEL=heads, COMPACT_HEADS=compact)
        if block:
            knobs["COMPACT_FP32_BACKWARD"] = False
        with kernel_knobs(knobs):
            attention_bwd.attention_core_backward(
                q, qhat, kv, q_pose, kv_pose, idx, masked, lse, z, sigma, kept, z, sigma, None, None,
                dropout_p=dropout, deterministic=deterministic, shared_kv=absorbed)

    return run


def _value_epilogue(splits: int):
    def run(call: Call, dtype):
        from knarpe_kernels.triton import attention_fwd

        if dtype == torch.float32:  # the epilogue kernel is for 16-bit inference only
            return
        B, M = 1, 64
        gen = torch.Generator().manual_seed(0)
        lead = (splits,) if splits > 1 else ()
        attention_fwd.value_epilogue(
            torch.randn(*lead, B, M, call.G, D, generator=gen), torch.randn(*lead, B, M, call.G, H, D_RPE, generator=gen),
            torch.randn(*lead, B, M, call.G, H, generator=gen), torch.rand(*lead, B, M, call.G, H, generator=gen),
            torch.randn(H, D // H, D_RPE, generator=gen).to(dtype), with_kept=True)  # as HPTR's layers (biases)

    return run


def _knn(call: Call, dtype, splits: int = 1, poses=torch.float32):
    from knarpe_kernels.triton import knn

    _, _, _, q_pose, kv_pose, _, kv_invalid = _inputs(1, call.k, torch.float32, poses=poses)
    saved, knn.KNN_SPLITS = knn.KNN_SPLITS, splits  # the split kernels: graph captures on the GPU
    try:
        knn.knn_select_triton(q_pose, kv_pose, call.k, kv_invalid=kv_invalid,
                              dist_limit=torch.full(q_pose.shape[:2], 1500.0))
    finally:
        knn.KNN_SPLITS = saved


def _knn_whole_rows(threshold: bool):
    """The whole-row plan (one program a row, forced as on a GPU with few rows), network or
    threshold first (``KNN_THRESHOLD_ROWS``)."""
    def run(call: Call, dtype):
        from knarpe_kernels.triton import knn

        saved = knn.KNN_WHOLE_ROW_SM_SHARE, knn.KNN_THRESHOLD_ROWS
        knn.KNN_WHOLE_ROW_SM_SHARE, knn.KNN_THRESHOLD_ROWS = 0, threshold
        try:
            _knn(call, dtype)
        finally:
            knn.KNN_WHOLE_ROW_SM_SHARE, knn.KNN_THRESHOLD_ROWS = saved

    return run


def _knn_split(call: Call, dtype):
    _knn(call, dtype, splits=4)


def _knn_fp64(call: Call, dtype):
    _knn(call, dtype, poses=torch.float64)


def _knn_q_invalid(call: Call, dtype):
    from knarpe_kernels.triton import knn

    _, _, _, q_pose, kv_pose, _, kv_invalid = _inputs(1, call.k, torch.float32)
    q_invalid = torch.zeros(q_pose.shape[:2], dtype=torch.bool)
    knn.knn_select_triton(q_pose, kv_pose, call.k, kv_invalid=kv_invalid, q_invalid=q_invalid,
                          dist_limit=torch.full(q_pose.shape[:2], 1500.0))


def _add_norm(call: Call, dtype):
    """HPTR's residual add + layer norm: [64 G, D] rows (G = 6: the anchor decoder's)."""
    from knarpe_kernels.triton import add_norm

    gen = torch.Generator().manual_seed(0)
    x, a = (torch.randn(64 * call.G, D, generator=gen).to(dtype) for _ in range(2))
    add_norm.add_layer_norm(x, a, torch.ones(D, dtype=dtype), torch.zeros(D, dtype=dtype), 1e-5)


CALLS = [
    Call("knn k=36", "knn", 1, 36, _knn),
    Call("knn k=72", "knn", 1, 72, _knn),
    Call("knn k=144", "knn", 1, 144, _knn),
    Call("knn k=360", "knn", 1, 360, _knn),
    Call("knn k=144 split", "knn", 1, 144, _knn_split),
    Call("knn k=360 split", "knn", 1, 360, _knn_split),
    Call("knn k=36 q_invalid", "knn", 1, 36, _knn_q_invalid),
    Call("knn k=360 whole rows", "knn", 1, 360, _knn_whole_rows(threshold=False)),
    Call("knn k=360 whole rows threshold", "knn", 1, 360, _knn_whole_rows(threshold=True)),
    Call("add + layer norm", "forward", 1, 36, _add_norm),
    Call("add + layer norm G=6", "forward", 6, 360, _add_norm),
    Call("fwd heads G=1 k=36", "forward", 1, 36, _forward(fused=False)),
    Call("fwd heads G=1 k=36 dropout", "forward", 1, 36, _forward(fused=False, dropout=0.1)),
    Call("fwd heads G=1 k=36 shared rows", "forward", 1, 36, _forward(fused=False, shared_rows=True)),
    Call("fwd tensor-core G=1 k=36", "forward", 1, 36, _forward(fused=False, heads=False)),
    Call("fwd tensor-core G=6 k=360", "forward", 6, 360, _forward(fused=False)),
    Call("fwd compact G=6 k=360", "forward", 6, 360, _forward(fused=False, compact=True)),
    Call("fwd one-launch G=1 k=36", "forward", 1, 36, _forward(fused=True)),
    Call("fwd one-launch compact G=6 k=360", "forward", 6, 360, _forward(fused=True, compact=True)),
    Call("fwd value epilogue G=6", "forward", 6, 360, _value_epilogue(splits=1)),
    Call("fwd value epilogue G=1 split", "forward", 1, 144, _value_epilogue(splits=5)),
    Call("bwd heads G=1 k=36", "backward", 1, 36, _backward(deterministic=False)),
    Call("bwd heads G=1 k=36 deterministic", "backward", 1, 36, _backward(deterministic=True)),
    Call("bwd heads G=1 k=36 dropout", "backward", 1, 36, _backward(deterministic=False, dropout=0.1)),
    Call("bwd tensor-core G=1 k=36", "backward", 1, 36, _backward(deterministic=False, heads=False)),
    Call("bwd tensor-core G=6 k=360", "backward", 6, 360, _backward(deterministic=False)),
    Call("bwd compact G=6 k=360", "backward", 6, 360, _backward(deterministic=False, compact=True)),
    Call("bwd block G=6 k=360", "backward", 6, 360, _backward(deterministic=False, block=True)),
    # fp64 poses (the kernels' fp64 geometry; poses from numpy float64 arrays). Named so that no
    # other group's --only substrings (tests/test_compile_sm90.py) select them
    Call("fp64 poses knn k=36", "knn", 1, 36, _knn_fp64),
    Call("fp64 poses heads fwd G=1 k=36", "forward", 1, 36, _forward(fused=False, poses=torch.float64)),
    Call("fp64 poses one-launch fwd G=1 k=36", "forward", 1, 36, _forward(fused=True, poses=torch.float64)),
    Call("fp64 poses tensor-core fwd G=6 k=360", "forward", 6, 360, _forward(fused=False, poses=torch.float64)),
    Call("fp64 poses heads bwd G=1 k=36", "backward", 1, 36, _backward(deterministic=False, poses=torch.float64)),
    Call("fp64 poses tensor-core bwd G=6 k=360", "backward", 6, 360,
         _backward(deterministic=False, poses=torch.float64)),
    # v33's absorbed key / value projections (absorbed.py) at enhance-TL's shape: G H = 4 rows
    Call("absorbed fwd G=1 k=72", "forward", 1, 72, _forward(fused=False, absorbed=True)),
    Call("absorbed fwd G=1 k=72 fp64 poses", "forward", 1, 72, _forward(fused=False, absorbed=True,
                                                                         poses=torch.float64)),
    Call("absorbed bwd G=1 k=72", "backward", 1, 72, _backward(deterministic=False, absorbed=True)),
    Call("absorbed bwd G=1 k=72 deterministic", "backward", 1, 72, _backward(deterministic=True, absorbed=True)),
]


def compile_all(calls: List[Call], dtypes: List[str], arch: int, autotune: bool = True,
                log: Callable[[str], None] = print) -> List[Compiled]:
    """Compile ``calls`` x ``dtypes`` for sm_``arch``; one record per compiled variant."""
    from triton.runtime.errors import OutOfResources

    if os.environ.get("TRITON_INTERPRET") == "1":
        raise RuntimeError("compile_report needs the compiler: run it without TRITON_INTERPRET=1")
    from knarpe_kernels.triton import attention_fwd

    records: List[Compiled] = []
    current = {"label": ""}
    saved = os.environ.get("KNARPE_AUTOTUNE")
    os.environ["KNARPE_AUTOTUNE"] = "1" if autotune else "0"
    warn_torch_core = attention_fwd.warn_torch_core

    def no_torch_fallback(kind, key, exc):
        # report a call no kernel variant fits instead of running its torch fallback
        raise exc

    attention_fwd.warn_torch_core = no_torch_fallback
    try:
        with compile_only(GPUTarget("cuda", arch, 32), records, lambda: current["label"]):
            for call in calls:
                for dtype_name in (["fp32"] if call.group == "knn" else dtypes):
                    current["label"] = f"{call.name} {dtype_name}"
                    first = len(records)
                    try:
                        call.run(call, DTYPES[dtype_name])
                    except (RuntimeError, OutOfResources) as exc:  # no variant of the call fits
                        fallback = isinstance(exc, attention_fwd.NoTensorCoreVariantFits)
                        why = ("on the GPU this call's core would run the torch reference: " if fallback else "")
                        records.append(Compiled(kernel="(launcher)", variant=current["label"], constexprs={},
                                                num_warps=0, num_stages=0, seconds=0.0,
                                                error=(why + str(exc).strip())[:600]))
                    for rec in records[first:]:
                        log(format_row(rec))
    finally:
        attention_fwd.warn_torch_core = warn_torch_core
        if saved is None:
            os.environ.pop("KNARPE_AUTOTUNE", None)
        else:
            os.environ["KNARPE_AUTOTUNE"] = saved
    return records


def format_row(rec: Compiled) -> str:
    config = " ".join(f"{k}={rec.constexprs[k]}" for k in ("BLOCK_K", "BLOCK_P", "BLOCK_M", "BLOCK_N")
                      if k in rec.constexprs)
    if rec.constexprs.get("COMPACT"):
        config += " compact"
    if rec.constexprs.get("DOT_PRECISION") not in (None, "tf32x3", "tf32"):
        config += f" {rec.constexprs['DOT_PRECISION']}"
    what = f"{rec.variant:<40} {rec.kernel:<26} {config:<30} w={rec.num_warps:<2}"
    if rec.error:
        return f"{what} FAILED: {rec.error}"
    spill = f"spill {rec.stack_bytes:>4} B {rec.spill_instructions:>4} ops" if rec.stack_bytes else "no spill"
    if rec.miscompiled_dots:
        what += f" MISCOMPILED DOT SHAPE {rec.miscompiled_dots}"
    if not rec.fits:
        return f"{what} regs {rec.registers:>3}  {spill:<20} smem {rec.shared_bytes / 1024:6.1f} KiB  DOES NOT FIT"
    loop = ""
    if rec.loop_instructions:
        loop = f"  loop {rec.loop_instructions:>5} ops"
        if rec.ideal_angles:
            loop += f", encoding x{rec.loop_angles / rec.ideal_angles:.1f}"
    return (f"{what} regs {rec.registers:>3}  {spill:<20} smem {rec.shared_bytes / 1024:6.1f} KiB  "
            f"{rec.programs_per_sm:>2} prog/SM ({rec.warps_per_sm:>2} warps, {rec.occupancy_limit}){loop}  "
            f"[{rec.seconds:.0f} s]")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", type=int, default=90, help="compute capability x10 (90: H100/H200)")
    parser.add_argument("--only", default="", help="groups (forward,backward,knn) or call-name substrings")
    parser.add_argument("--dtypes", default="fp32,bf16")
    parser.add_argument("--fixed", action="store_true", help="only the KNARPE_AUTOTUNE=0 configs")
    parser.add_argument("--tf32", action="store_true",
                        help="fp32 dots as tf32 (torch.backends.cuda.matmul.allow_tf32) instead of 3xTF32")
    parser.add_argument("--fp32-dots", choices=("tf32x3", "ieee"), default=None,
                        help="override the fp32 dot precision of the tensor-core kernels (experiments)")
    parser.add_argument("--shape", default=None, metavar="D,H,D_RPE",
                        help="layer shape instead of HPTR's 256,4,256 (d_head = D / H)")
    parser.add_argument("--out", type=Path, default=None, help="write the records as JSON")
    args = parser.parse_args(argv)
    if args.shape:
        global D, H, D_RPE
        try:
            D, H, D_RPE = (int(v) for v in args.shape.split(","))
        except ValueError:
            parser.error(f"--shape: expected three integers D,H,D_RPE, got {args.shape!r}")
        if D % H or D_RPE % 8:
            parser.error(f"--shape: D must be a multiple of H and D_RPE of 8, got {args.shape!r}")
    wanted = [w.strip() for w in args.only.split(",") if w.strip()]
    calls = [c for c in CALLS if not wanted or c.group in wanted or any(w in c.name for w in wanted)]
    if args.arch not in SM_LIMITS:
        parser.error(f"--arch: {args.arch} is not one of {sorted(SM_LIMITS)}")
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    for d in dtypes:
        if d not in DTYPES:
            parser.error(f"--dtypes: {d!r} is not one of {sorted(DTYPES)}")
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    if args.fp32_dots:
        from knarpe_kernels.triton import attention_fwd

        chosen = attention_fwd._dot_precision
        attention_fwd._dot_precision = lambda dtype: args.fp32_dots if dtype == torch.float32 else chosen(dtype)
    start = time.perf_counter()
    records = compile_all(calls, dtypes, args.arch, autotune=not args.fixed)
    failed = [r for r in records if r.error]
    spilled = [r for r in records if not r.error and (r.stack_bytes or r.local_bytes)]
    too_big = [r for r in records if r.fits is False]
    bad_dots = [r for r in records if r.miscompiled_dots]
    print(f"\n{len(records)} variants for sm_{args.arch} in {time.perf_counter() - start:.0f} s: "
          f"{len(failed)} failed (compiler error, or no variant of a call fits), {len(too_big)} do not fit "
          f"(the launchers moved on), {len(spilled)} spill registers, {len(bad_dots)} have a dot shape "
          f"Triton 3.6 miscompiles (16-bit, K < 32, kWidth 8)")
    if args.out:
        payload = {"arch": args.arch, "shape": {"D": D, "H": H, "d_rpe": D_RPE},
                   "triton": triton.__version__, "torch": torch.__version__,
                   "records": [dataclasses.asdict(r) for r in records]}
        args.out.write_text(json.dumps(payload, indent=1))
    return 1 if failed or bad_dots else 0


if __name__ == "__main__":
    raise SystemExit(main())
