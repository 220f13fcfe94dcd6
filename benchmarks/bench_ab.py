"""Kernel variants side by side (the A/B runs of docs/perf-notes.md), a phase of gpu_check.py.

For each headline case and dtype, with the selection given (the attention kernel alone) and
for the whole call (selection included, eager and as a CUDA-graph replay):

* G = 1 cases: the heads kernel (default) vs the tensor-core kernel (``HEADS_KERNEL = False``);
* G > 1 cases: whole neighbour lists (default) vs lists split over programs (``SPLITS = None``,
  the heuristic of ``split_count``), each with block-diagonal (default) or compact
  (``COMPACT_HEADS = True``: per-head k/v dots, [rows, d_head] v accumulators) heads;
* fp32 only: the tensor-core kernel with 3xTF32 dots (``FP32_TENSOR_CORE_DOTS``) beside the
  default "ieee" dots (3xTF32 at BLOCK_K = 16 was wrong on the H200, session 24);
* opt-in, named with ``--ab-kernels``: v34's 3xTF32 logits over column chunks
  (``CHUNKED_TENSOR_CORE_DOTS``), and the "ieee" logits' chunk width (``FMA_DOT_CHUNK`` 16 / 32 /
  64; 16 is the default since v35), and the G > 1 forward's launch configs before v37
  (``attention_fwd.GROUP_LAUNCH_CONFIGS = False``: "whole+pre-v37"), and the fp32 G > 1 backward's
  block-diagonal layout before v38 (``COMPACT_FP32_BACKWARD = False``: "whole+pre-v38"), and
  before v39 the 16-bit G > 1 forward's block-diagonal layout and graph mode's split rule of 4
  programs per SM (``COMPACT_16BIT_FORWARD = False``, ``GROUP_SPLIT_PROGRAMS_PER_SM = 4``: "whole+pre-v39");
* few queries over many keys (enhance-TL, enhance-agent): v33's absorbed key / value
  projections (``absorbed.ABSORBED_KEYS``: no [B, N, 2D] key projection) beside the heads kernel,
  with each variant's peak memory of the no-grad call (``peak_mib``, CUDA).

Every variant is checked against the float64 reference on the same selection (rel err), so a
fast wrong variant shows. Rows go to ``<slug>-ab.json``. ``--cases`` may name any headline case
(the B = 3 ones, many agents), ``--variants`` keep fp32 or bf16-autocast only.
"""

from __future__ import annotations

import contextlib
from typing import Dict, Iterator, List

import torch

from benchmarks import cases as C
from benchmarks.bench_forward import Ctx, bench, capture_graph, kernel_profile, log_kernel_line, rel_err
from benchmarks.layer_memory import peak_mib

VARIANT_KNOBS = {
    "heads": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False),
    "dots": dict(HEADS_KERNEL=False, SPLITS=1, COMPACT_HEADS=False),
    "whole": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False),
    "split": dict(HEADS_KERNEL=True, SPLITS=None, COMPACT_HEADS=False),
    "compact": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=True),
    "compact+split": dict(HEADS_KERNEL=True, SPLITS=None, COMPACT_HEADS=True),
    # fp32 only: the tensor-core kernel with 3xTF32 dots (BLOCK_K >= 32) instead of "ieee" ones
    "dots+3xtf32": dict(HEADS_KERNEL=False, SPLITS=1, COMPACT_HEADS=False, FP32_TENSOR_CORE_DOTS=True),
    "whole+3xtf32": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, FP32_TENSOR_CORE_DOTS=True),
    # v33 (absorbed.py): calls of few queries over many keys skip the key projection
    "absorbed": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, ABSORBED_KEYS=True),
    # opt-in (only when --ab-kernels names them): v34's chunked 3xTF32 logits (the guard in
    # attention_fwd.fma_dot_chunk keeps them at >= 32 columns: 16 were wrong on the H200, session
    # 49), and the "ieee" logits' chunk width (16 is the default since v35; 32 was before it)
    "whole+chunked-3xtf32": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, FP32_TENSOR_CORE_DOTS=True,
                                 CHUNKED_TENSOR_CORE_DOTS=True, FMA_DOT_CHUNK=32),
    "whole+chunk16": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, FMA_DOT_CHUNK=16),
    "whole+chunk32": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, FMA_DOT_CHUNK=32),
    "whole+chunk64": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, FMA_DOT_CHUNK=64),
    # opt-in: the G > 1 forward's launch configs before v37 (32 / 16 slots, Triton's 3 stages)
    "whole+pre-v37": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, GROUP_LAUNCH_CONFIGS=False),
    # opt-in, fp32 only: the G > 1 backward in the block-diagonal layout, as before v38 (compact first)
    "whole+pre-v38": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, COMPACT_FP32_BACKWARD=False),
    # opt-in: before v39, the 16-bit G > 1 forward block-diagonal first and graph mode splitting lists
    # up to 4 programs per SM (512 agents then took 2 splits; the fp32 rows show the split rule alone)
    "whole+pre-v39": dict(HEADS_KERNEL=True, SPLITS=1, COMPACT_HEADS=False, COMPACT_16BIT_FORWARD=False,
                          GROUP_SPLIT_PROGRAMS_PER_SM=4),
}
# fp32 dots only: the 3xTF32 knobs, and the chunk width of "ieee" dots (16-bit dots never chunk)
FP32_ONLY = tuple(name for name, knobs in VARIANT_KNOBS.items()
                  if knobs.get("FP32_TENSOR_CORE_DOTS") or "FMA_DOT_CHUNK" in knobs or "COMPACT_FP32_BACKWARD" in knobs)
TENSOR_CORE_FP32 = tuple(name for name, knobs in VARIANT_KNOBS.items() if knobs.get("FP32_TENSOR_CORE_DOTS"))


@contextlib.contextmanager
def kernel_knobs(knobs: Dict) -> Iterator[None]:
    """Set module-level knobs of attention_fwd (COMPACT_HEADS, SPLITS, ...) and absorbed.py's
    ABSORBED_KEYS (off unless given: the standard path) inside the block; the old values come back
    on exit, also when the block raises."""
    from knarpe_kernels.triton import absorbed, attention_fwd

    knobs = {"ABSORBED_KEYS": False, **knobs}
    where = {name: absorbed if name == "ABSORBED_KEYS" else attention_fwd for name in knobs}
    old = {name: getattr(where[name], name) for name in knobs}
    for name, value in knobs.items():
        setattr(where[name], name, value)
    try:
        yield
    finally:
        for name, value in old.items():
            setattr(where[name], name, value)


def run_ab(ctx: Ctx) -> None:
    from knarpe_kernels.triton.knn import knn_select_triton

    if not ctx.is_cuda and not ctx.interp:
        ctx.log("ab: the kernels need CUDA, or TRITON_INTERPRET=1 on the CPU; nothing to do")
        return
    picked = [c for c in C.CASES if c.name in ("intra-map B=1", "enhance-TL", "enhance-agent", "anchor-to-all B=1")]
    if ctx.args.cases:  # any headline case by name or family (the B = 3 and large ones too)
        picked, unmatched = C.pick_cases(C.CASES, ctx.args.cases)
        if unmatched:
            ctx.log(f"ab: --cases names no case: {unmatched}")
    asked = [n.strip() for n in (ctx.args.ab_kernels or "").split(",") if n.strip()]
    unknown = [n for n in asked if n not in VARIANT_KNOBS]
    if unknown:
        raise ValueError(f"--ab-kernels: {unknown} not among {sorted(VARIANT_KNOBS)}")
    dtypes = [(None, "fp32"), (torch.bfloat16, "bf16-autocast")]
    if ctx.args.variants:
        dtypes = [(dt, name) for dt, name in dtypes if name in ctx.args.variants.split(",")]
    if not ctx.is_cuda:  # the interpreter: the same variants on CPU-sized cases (CI runs this)
        picked = [C.tiny(c) for c in picked]
    for case in picked:
        scene = C.make_scene(case, device=ctx.device, seed=ctx.args.seed)
        module = C.make_module(case, device=ctx.device, seed=ctx.args.seed, backend="triton")
        ref64 = C.module_copy(module, dtype=torch.float64, backend="reference")
        with torch.no_grad():
            knn = knn_select_triton(scene["q_pose"], scene["kv_pose"], case.k, kv_invalid=scene["kv_invalid"])
            expect = ref64(scene["q"].double(), scene["kv"].double(), scene["q_pose"], scene["kv_pose"], knn=knn)
        names: List[str] = (["heads", "dots", "dots+3xtf32"] if case.G == 1
                            else ["whole", "whole+3xtf32", "split", "compact", "compact+split"])
        if case.q_kind != "self" and case.G == 1:
            names.append("absorbed")
        if asked:
            names = asked
        expect_grad = train_step(ref64, {**scene, "q": scene["q"].double(), "kv": scene["kv"].double()}, knn) \
            if case.G > 1 else None
        for dtype, dname in dtypes:
            for name in names:
                if name in FP32_ONLY and dtype is not None:
                    continue  # 16-bit dots: the knob changes nothing
                if name in TENSOR_CORE_FP32 and not ctx.is_cuda:
                    continue  # the interpreter's dots are "ieee" whatever the knob says
                base = {"case": case.name, "variant": dname, "kernel": name}

                def measure(name=name, dtype=dtype):
                    with kernel_knobs(VARIANT_KNOBS[name]):
                        with torch.no_grad(), torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=dtype is not None):
                            args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"])
                            out = module(*args, knn=knn)
                            row = {"status": "ok", "rel_err": rel_err(out, expect), "dtype": str(out.dtype)}
                            row["attention_ms"] = bench(ctx, lambda: module(*args, knn=knn))["ms"]
                            full = lambda: module(*args, case.k, kv_invalid=scene["kv_invalid"])  # noqa: E731
                            row["call_ms"] = bench(ctx, full)["ms"]
                            row["graph_ms"] = None
                            if ctx.is_cuda:
                                replay = capture_graph(full).refresh_and_replay
                                row["graph_ms"] = bench(ctx, replay)["ms"]
                                row.update(kernel_profile(ctx, replay))
                            row["peak_mib"] = peak_mib(full) if ctx.is_cuda else None
                        if case.G > 1:  # forward + backward (the backward kernel has the same variants)
                            with torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=dtype is not None):
                                train = lambda: train_step(module, scene, knn)  # noqa: E731
                                row["grad_rel_err"] = rel_err(train(), expect_grad)
                                row["fwd_bwd_ms"] = bench(ctx, train)["ms"]
                    return row

                row = ctx.item(f"{case.name}|{dname}|{name}", "ab", base, measure, timeout_s=ctx.args.item_timeout)
                if row:
                    ctx.log(f"ab {case.name} {dname} {name}: err {row['rel_err']:.1e} attention "
                            f"{row['attention_ms']:.3f} ms, call {row['call_ms']:.3f}, graph {_ms(row['graph_ms'])}, "
                            f"fwd+bwd {_ms(row.get('fwd_bwd_ms'))} (grad err {_err(row.get('grad_rel_err')).strip()}), "
                            f"peak {_mib(row.get('peak_mib')).strip()} MiB")
                    log_kernel_line(ctx, row)


def train_step(module, scene, knn):
    """Gradient of q for the loss sum(out * w) with a fixed w (the same for every variant)."""
    q = scene["q"].detach().clone().requires_grad_()
    out = module(q, scene["kv"], scene["q_pose"], scene["kv_pose"], knn=knn)
    w = torch.linspace(-1.0, 1.0, out.numel(), device=out.device, dtype=torch.float32).view_as(out)
    (out.float() * w).sum().backward()
    return q.grad


def _ms(x) -> str:
    return "-" if x is None else f"{x:7.3f}"


def _err(x) -> str:
    return "-" if x is None else f"{x:8.1e}"


def format_rows(rows: List[Dict]) -> List[str]:
    lines = [f"  {'case':20s} {'dtype':13s} {'kernel':13s} {'attn':>7s} {'call':>7s} {'graph':>7s} {'rel err':>8s} "
             f"{'fwd+bwd':>7s} {'grad err':>8s} {'MiB':>6s}"]
    for r in rows:
        if r.get("status") != "ok":
            lines.append(f"  {r.get('case', '')[:20]:20s} {r.get('variant', ''):13s} {r.get('kernel', ''):13s} "
                         f"{r.get('status')}: {str(r.get('error', ''))[:60]}")
            continue
        lines.append(f"  {r['case'][:20]:20s} {r['variant']:13s} {r['kernel']:13s} {r['attention_ms']:7.3f} "
                     f"{r['call_ms']:7.3f} {_ms(r['graph_ms']):>7s} {r['rel_err']:8.1e} {_ms(r.get('fwd_bwd_ms')):>7s} "
                     f"{_err(r.get('grad_rel_err')):>8s} {_mib(r.get('peak_mib')):>6s}")
    return lines


def _mib(x) -> str:
    return "-" if x is None else f"{x:6.2f}"
