"""The G = 6 anchor-decoder cores alone, per layout and list split (kernel time, no host time).

    python benchmarks/group_probe.py [--agents 64,512] [--dtypes bf16,fp32] [--out DIR]     # GPU
    TRITON_INTERPRET=1 python benchmarks/group_probe.py --tiny                               # CPU, runs once
    ncu -k regex:_knarpe_fwd_kernel\|_bwd_query_kernel python benchmarks/group_probe.py --once ...  # profile

HPTR's anchor decoder attends from 6 anchors per agent to all tokens (k = 360, G = 6): at 512
agents its two layers took 1035 us of the 2.67 ms graphed offline forward and 1213 + 1508 us of the
12.8 ms training step (H200, v21). The whole-model A/B (bench_hptr on two trees) costs ~100 s of
device time a tree; this times the same kernels in one process, each variant beside the others:

* the forward core (``attention_core_forward`` with a given selection): whole lists and graph
  mode's split plan, each in the block-diagonal and in the compact layout
  (``attention_fwd.COMPACT_HEADS``), without dropout (inference) and with ``--dropout`` (training);
* with ``--heads 4,2``, the same at half the heads (d_head and d_rpe kept): the work of one of two
  programs if a query row's heads were split over two (perf-notes, v36);
* with ``--configs 32x8x3,64x8x1``, only the forward (whole lists, no dropout) and the atomic
  backward at each launch config (BLOCK_K x warps x pipeline stages) of the two G = 6 kernels,
  with each config's outputs and gradients compared to the first's;
* the backward core with atomics (as the model runs it), whole lists and, where the tree has it,
  lists split by v23's rule (``attention_bwd.GROUP_BACKWARD_SPLITS``), each layout; and the
  deterministic backward (whole lists, the default layout).

Each time is the median of ``triton.testing.do_bench_cudagraph`` in microseconds (benchmarks/
heads_probe.py's timer). It uses only the launchers' module flags, so the same file also runs in an
older tree's copy (``cp benchmarks/group_probe.py benchmarks/heads_probe.py BASE/benchmarks/``,
heads_probe for its input and timer helpers; flags the older launchers lack are skipped):
that is how a kernel change is timed beside its baseline. Records go to DIR/group_probe.json, a
table last.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch  # noqa: E402
import triton  # noqa: E402

from knarpe_kernels import dispatch  # noqa: E402
from knarpe_kernels.triton import attention_bwd as B  # noqa: E402
from knarpe_kernels.triton import attention_fwd as F  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # heads_probe beside this file
from heads_probe import core_inputs, scene_poses, timer  # noqa: E402

DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}
G, K, MAP, LIGHTS = 6, 360, 1024, 40  # anchors per agent, neighbours, map polylines, traffic lights


def make_inputs(agents, dtype, device, D, H, d_rpe, n_map=MAP, n_tl=LIGHTS, k=K, seed=0):
    """Core inputs of one anchor-to-all layer: queries are the agents (the last tokens of kv), each
    with G anchor rows, and each agent's k nearest tokens its selection (heads_probe's helpers)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    kv_pose = scene_poses(n_map + n_tl + agents, g)
    return core_inputs(kv_pose[:, -agents:].clone(), kv_pose, k, G, dtype, device, D, H, d_rpe, g)


@contextlib.contextmanager
def flags(module, **values):
    """Set module-level switches for a block (a flag the module lacks: skipped by the caller)."""
    saved = {name: getattr(module, name) for name in values}
    for name, value in values.items():
        setattr(module, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(module, name, value)


def layout_flags(layout):
    """attention_fwd's switches that make every G = 6 launch take ``layout`` ("block" / "compact"):
    COMPACT_HEADS, v38's COMPACT_FP32_BACKWARD (the fp32 backward otherwise runs compact first) and
    v39's COMPACT_16BIT_FORWARD (the 16-bit forward likewise), where the tree has them."""
    values = {"COMPACT_HEADS": layout == "compact"}
    for name in ("COMPACT_FP32_BACKWARD", "COMPACT_16BIT_FORWARD"):
        if hasattr(F, name):
            values[name] = layout == "compact"
    return values


def group_splits(rule, agents, k, device):
    """The split count ``rule`` (split_count / heads_backward_splits) gives G = 6 rows of
    ``agents`` queries; an older tree's rule, which takes no G, for its one rule."""
    try:
        return rule(1, agents, k, device, G=G)[0]
    except TypeError:
        return rule(1, agents, k, device)[0]


def output_grads(z, sigma, device):
    """Fixed random gradients of the forward core's z and sigma (the same draws in every mode)."""
    gen = torch.Generator(device="cpu").manual_seed(1)
    dz = torch.randn(z.shape, generator=gen).to(device)
    dsigma = torch.randn(sigma.shape, generator=gen).to(device) * 0.1
    return dz, dsigma


def core_backward(inp, fwd, dz, dsigma, dropout_p, seed, deterministic=False):
    """attention_core_backward on ``inp`` and a forward core's outputs ``fwd``."""
    z, sigma, lse, kept, idx, masked = fwd
    return B.attention_core_backward(inp["q_scaled"], inp["qhat"], inp["kv_proj"], inp["q_pose"], inp["kv_pose"],
                                     idx, masked, lse, z, sigma, kept, dz, dsigma, None, None,
                                     dropout_p=dropout_p, seed=seed, deterministic=deterministic)


def probe(agents, dtype, device, t, D, H, d_rpe, dropout_p, records, deadline, k=K, n_map=MAP, n_tl=LIGHTS):
    inp = make_inputs(agents, dtype, device, D, H, d_rpe, n_map=n_map, n_tl=n_tl, k=k)
    knn = (inp["idx"], inp["masked"])
    seed = torch.zeros(1, dtype=torch.int64, device=device)  # a tensor: capturable
    core = dict(q_scaled=inp["q_scaled"], qhat=inp["qhat"], kv_proj=inp["kv_proj"], q_pose=inp["q_pose"],
                kv_pose=inp["kv_pose"], seed=seed)
    base = dict(agents=agents, N=inp["kv_proj"].shape[1], k=k, G=G, D=D, H=H,
                dtype=str(dtype).replace("torch.", ""))
    layouts = ("block", "compact") if F.compact_possible(D, H) else ("block",)
    has_group_splits = hasattr(B, "GROUP_BACKWARD_SPLITS")

    def rec(kind, us, **extra):
        records.append(dict(base, kind=kind, us=us, **extra))
        print(f"  A{agents:<4d} {base['dtype']:8s} H{H} {kind:44s} {us:9.1f} us  {extra if extra else ''}", flush=True)

    for p in sorted({0.0, dropout_p}):
        for layout in layouts:
            with flags(F, **layout_flags(layout)):
                for plan in ("whole", "graph-split"):
                    if time.time() > deadline:
                        return

                    def fwd_call(plan=plan, p=p):
                        with (dispatch.graph_mode() if plan == "graph-split" else contextlib.nullcontext()):
                            return F.attention_core_forward(**core, k=k, knn=knn, dropout_p=p)
                    with (dispatch.graph_mode() if plan == "graph-split" else contextlib.nullcontext()):
                        splits = group_splits(F.split_count, agents, k, device)
                    us, ran = timed_layout(t, fwd_call, "forward")
                    rec(f"fwd core p={p:g} {layout} ({plan})", us, splits=splits, dropout_p=p, layout=layout, ran=ran)
    fwd = F.attention_core_forward(**core, k=k, knn=knn, dropout_p=dropout_p)
    dz, dsigma = output_grads(fwd[0], fwd[1], device)

    def bwd_call(det=False):
        return core_backward(inp, fwd, dz, dsigma, dropout_p, seed, det)
    for layout in layouts:
        for split in ((False, True) if has_group_splits else (False,)):
            if time.time() > deadline:
                return
            with flags(F, **layout_flags(layout)), (flags(B, GROUP_BACKWARD_SPLITS=split)
                                                                 if has_group_splits else contextlib.nullcontext()):
                splits = group_splits(B.heads_backward_splits, agents, k, device) if split else 1
                us, ran = timed_layout(t, bwd_call, "backward")
                rec(f"bwd core p={dropout_p:g} {layout} ({'v23 split' if split else 'whole'})", us,
                    splits=splits, dropout_p=dropout_p, layout=layout, ran=ran)
    if time.time() < deadline:
        us, ran = timed_layout(t, lambda: bwd_call(True), "backward")
        rec(f"bwd core p={dropout_p:g} deterministic", us, dropout_p=dropout_p, ran=ran)


def parse_configs(text):
    """'32x8x3,64x8x1' -> [dict(BLOCK_K=32, num_warps=8, num_stages=3), ...]"""
    configs = []
    for item in (v.strip() for v in text.split(",")):
        if not item:
            continue
        try:
            bk, w, st = (int(v) for v in item.split("x"))
        except ValueError:
            raise ValueError(f"--configs: {item!r} is not BLOCK_KxWARPSxSTAGES (e.g. 32x8x3)") from None
        if bk < 16 or bk & (bk - 1) or w not in (1, 2, 4, 8, 16) or st < 1:
            raise ValueError(f"--configs: {item!r} needs BLOCK_K a power of two >= 16, warps 1-16, stages >= 1")
        configs.append(dict(BLOCK_K=bk, num_warps=w, num_stages=st))
    return configs


@contextlib.contextmanager
def launch_config(config):
    """The G = 6 forward and backward kernels launch with ``config``, autotuning or not."""
    fwd_pick, bwd_pick = F.pick_kernel, B.pick_kernel

    def pick(original, jit_of_g6):
        def chosen(tuned, jit, interpreter_config, fixed_config):
            if jit is jit_of_g6:
                return jit, dict(config)
            return original(tuned, jit, interpreter_config, fixed_config)
        return chosen
    F.pick_kernel, B.pick_kernel = pick(fwd_pick, F._knarpe_fwd_jit), pick(bwd_pick, B._bwd_query_jit)
    try:
        yield
    finally:
        F.pick_kernel, B.pick_kernel = fwd_pick, bwd_pick


def timed_layout(t, fn, kind):
    """(t(fn), the layout its ``kind`` ("forward" / "backward") tensor-core launch ran: "block",
    "compact", or "?" where nothing recorded it). A launcher falls back to the compact layout where
    the block-diagonal kernel needs more shared memory than the GPU has
    (``attention_fwd.launch_tensor_core``); session 51 found that a forced config had timed the
    compact backward that way (16 x 8 x 2: 262 KiB block-diagonal on sm_90)."""
    original = getattr(F, "launch_tensor_core", None)
    if original is None:  # an older tree's launchers
        return t(fn), "?"
    ran = {}

    def recording(kind_, key, variants, launch):
        variant = original(kind_, key, variants, launch)
        ran[kind_] = "compact" if variant[0] else "block"
        return variant
    with flags(F, launch_tensor_core=recording):
        us = t(fn)
    return us, ran.get(kind, "?")


def rel_diff(a, b):
    scale = b.double().abs().max().clamp_min(1e-30)
    return float((a.double() - b.double()).abs().max() / scale)


def config_probe(agents, dtype, device, t, D, H, d_rpe, configs, records, deadline, k=K, n_map=MAP, n_tl=LIGHTS):
    """The forward (whole lists, p = 0) and atomic backward of the G = 6 kernels at each launch config;
    outputs and gradients against the first config's (a config Triton compiles wrongly shows here)."""
    inp = make_inputs(agents, dtype, device, D, H, d_rpe, n_map=n_map, n_tl=n_tl, k=k)
    knn = (inp["idx"], inp["masked"])
    seed = torch.zeros(1, dtype=torch.int64, device=device)
    args = (inp["q_scaled"], inp["qhat"], inp["kv_proj"], inp["q_pose"], inp["kv_pose"])
    first = None
    for config in configs:
        if time.time() > deadline:
            return
        name = "{BLOCK_K}x{num_warps}x{num_stages}".format(**config)
        getattr(F, "TENSOR_CORE_TOO_BIG", {}).clear()  # keyed by shape, not config: each config tries the default layout first
        with launch_config(config):
            def fwd_call():
                return F.attention_core_forward(*args, k=k, knn=knn, dropout_p=0.0, seed=seed)
            out = fwd_call()
            if first is None:
                dz, dsigma = output_grads(out[0], out[1], device)

            def bwd_call(out=out):
                return core_backward(inp, out, dz, dsigma, 0.0, seed)
            grads = bwd_call()
            if first is None:
                first = (out, grads)
            err = max(rel_diff(a, b) for a, b in zip(out[:2], first[0][:2]))
            grad_err = max(rel_diff(a, b) for a, b in zip(grads, first[1]) if a is not None)
            base = dict(agents=agents, N=inp["kv_proj"].shape[1], k=k, G=G, D=D, H=H,
                        dtype=str(dtype).replace("torch.", ""), config=name)
            for kind, launch, fn in (("fwd core p=0 config", "forward", fwd_call),
                                     ("bwd core p=0 config", "backward", bwd_call)):
                us, layout = timed_layout(t, fn, launch)
                records.append(dict(base, kind=f"{kind} {name} {layout}", us=us, layout=layout, rel_diff=err,
                                    grad_rel_diff=grad_err))
                print(f"  A{agents:<4d} {base['dtype']:8s} {kind} {name:10s} {layout:7s} {us:9.1f} us  "
                      f"vs first config: out {err:.1e}, grads {grad_err:.1e}", flush=True)


def run_once(agents, dtype, device, D, H, d_rpe, dropout_p, k=K, n_map=MAP, n_tl=LIGHTS):
    """One forward core (whole lists) and one atomic backward core, eagerly: for a profiler (ncu),
    which then sees each G = 6 kernel exactly once per dtype and agent count."""
    inp = make_inputs(agents, dtype, device, D, H, d_rpe, n_map=n_map, n_tl=n_tl, k=k)
    seed = torch.zeros(1, dtype=torch.int64, device=device)
    fwd = F.attention_core_forward(inp["q_scaled"], inp["qhat"], inp["kv_proj"], inp["q_pose"], inp["kv_pose"], k=k,
                                   knn=(inp["idx"], inp["masked"]), dropout_p=dropout_p, seed=seed)
    grads = core_backward(inp, fwd, *output_grads(fwd[0], fwd[1], device), dropout_p, seed)
    if device.type == "cuda":
        torch.cuda.synchronize()
    finite = all(bool(torch.isfinite(g).all()) for g in grads if g is not None)
    print(f"group_probe --once: A{agents} {str(dtype).replace('torch.', '')} H{H} forward and backward ran"
          f" (gradients finite: {finite})", flush=True)
    return finite


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", default="64,512", help="comma list of agent counts (N = 1064 + agents)")
    p.add_argument("--dtypes", default="bf16")
    p.add_argument("--dropout", type=float, default=0.1, help="attention dropout of the training rows")
    p.add_argument("--budget-s", type=float, default=150.0)
    p.add_argument("--rep-ms", type=float, default=30.0)
    p.add_argument("--heads", default=None,
                   help="comma list of head counts, d_head and d_rpe kept (default: HPTR's 4; tiny 2). "
                   "'4,2' times a query row's heads whole and half of them, the work of one program if "
                   "the heads were split over two (perf-notes, v36): the split pays if 2 x t(2) < t(4)")
    p.add_argument("--tiny", action="store_true", help="CPU interpreter shapes (D 32, H 2, d_rpe 32, k 21)")
    p.add_argument("--configs", default=None,
                   help="comma list of BLOCK_KxWARPSxSTAGES launch configs of the G = 6 kernels: times only "
                   "their forward (whole lists, p = 0) and atomic backward at each, checked against the first")
    p.add_argument("--once", action="store_true",
                   help="run each dtype and agent count's forward and backward core once, untimed, and stop "
                   "(for ncu; --dropout applies, 0 for the inference kernels)")
    p.add_argument("--out", default=os.environ.get("OUT", "."))
    a = p.parse_args(argv)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    tiny = a.tiny or device.type != "cuda"
    D, H, d_rpe = (32, 2, 32) if tiny else (256, 4, 256)
    head_counts = [int(v) for v in a.heads.split(",") if v] if a.heads else [H]
    bad = [h for h in head_counts if h < 1 or h > H or H % h]
    if bad:
        p.error(f"--heads: {bad} must divide {H} (the shape's heads)")
    sizes = dict(k=21, n_map=30, n_tl=3) if tiny else {}
    agents = [5] if tiny else [int(v) for v in a.agents.split(",") if v]
    if a.once:
        for dname in a.dtypes.split(","):
            for count in agents:
                for heads in head_counts:
                    run_once(count, DTYPES[dname], device, D // H * heads, heads, d_rpe, a.dropout, **sizes)
        return
    try:
        configs = parse_configs(a.configs) if a.configs else None
    except ValueError as exc:
        p.error(str(exc))
    t = timer(device, a.rep_ms)
    deadline = time.time() + a.budget_s
    records = []
    name = torch.cuda.get_device_name() if device.type == "cuda" else "cpu (interpreter)"
    print(f"group_probe: {name} | torch {torch.__version__} | triton {triton.__version__}", flush=True)
    for dname in a.dtypes.split(","):
        for count in agents:
            for heads in head_counts:
                if time.time() > deadline:
                    break
                if configs:
                    config_probe(count, DTYPES[dname], device, t, D // H * heads, heads, d_rpe, configs, records,
                                 deadline, **sizes)
                else:
                    probe(count, DTYPES[dname], device, t, D // H * heads, heads, d_rpe, a.dropout, records,
                          deadline, **sizes)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(device=name, torch=torch.__version__, triton=triton.__version__, D=D, H=H, d_rpe=d_rpe, G=G)
    (out / "group_probe.json").write_text(json.dumps(dict(meta=meta, records=records), indent=1))
    print(f"\nG = {G} cores, us (median of a CUDA graph's replays); dropout {a.dropout} for the training rows")
    for r in records:
        print(f"A{r['agents']:<4d} {r['dtype']:5s} H{r['H']} {r['kind']:44s} {r['us']:9.1f}")


if __name__ == "__main__":
    main()
