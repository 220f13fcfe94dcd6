"""The one-call GPU check of knarpe_kernels: environment and measured ceilings, correctness
sweep, forward / KNN / backward timings, floors; JSON results, a log, and a table printed last.

    python benchmarks/gpu_check.py --out OUT [--quick] [--only check,sanitize,forward,knn,ab,backward,hptr]
    python benchmarks/gpu_check.py --device cpu --quick --out /tmp/smoke   # CPU smoke test
    TRITON_INTERPRET=1 python benchmarks/gpu_check.py --device cpu --quick --out /tmp/smoke

Robustness: each phase runs in its own process (a crashed CUDA context, a segfault or a hang
costs only the item it happened in: the phase is restarted past it), every item is caught and
recorded (status ok / error / unavailable / skipped / timeout / crashed), results are rewritten
after every row, and the whole run keeps to --budget-s (default 540 s on CUDA; phases share it and
skip what does not fit, saying so).

Output in OUT: <slug>-env.json, <slug>-check.json, <slug>-forward.json, <slug>-knn.json,
<slug>-backward.json (slug = the device name, e.g. nvidia-h100-80gb-hbm3), gpu_check.log,
summary.txt (the final table, also printed last).

Phases:
  env       device, versions; ceilings measured in this run: device-to-device copy GB/s,
            L2-resident read GB/s, 8192^3 matmul TFLOP/s (bf16, fp32, tf32), sin+cos rate of a
            Triton kernel (G sincos/s, tl.sin / tl.cos as the attention kernel calls them)
  check     correctness: every case x (fp32, bf16 autocast [, bf16 cast, fp32 tf32]), Triton
            fused and pre-selected paths vs the reference in float64 on the same inputs and the
            same selection (rel err = ||out - ref|| / ||ref||; bounds fp32 1e-5, tf32 3e-4,
            bf16 1e-2; NaN never passes; outputs poisoned with NaN), exact neighbour sets of
            knn_select and of the fused kernel vs the dense reference (ties told apart), random
            small shapes (odd M, N, k not a power of two, G 1/6, B > 1, d_head 16..128, masks,
            dist_limit float/tensor, k > N), and two shapes whose offsets pass 2**31 elements
  forward   see bench_forward.py; knn: see bench_forward.run_knn; backward: bench_backward.py
  sanitize  compute-sanitizer memcheck and racecheck on small calls of every kernel path
            (benchmarks/sanitize_case.py)
  ab        kernel variants side by side (heads vs tensor-core kernel, split vs whole lists):
            bench_ab.py
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("env", "gputests", "check", "sanitize", "forward", "knn", "ab", "backward", "hptr")
# shares of the budget
WEIGHTS = {"env": 0.04, "gputests": 0.09, "check": 0.17, "sanitize": 0.06, "forward": 0.23, "knn": 0.06, "ab": 0.08,
           "backward": 0.15, "hptr": 0.12}


# --------------------------------------------------------------------------------------------
# arguments
# --------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=os.environ.get("OUT", "benchmarks/results/latest"), help="output folder")
    p.add_argument("--device", default=None, help="cuda (default when available) or cpu")
    p.add_argument("--quick", action="store_true", help="fewer variants, shapes and compiled cases")
    p.add_argument("--only", default=None, help="comma list of phases among gputests,check,sanitize,forward,"
                   "knn,ab,backward,hptr (env always runs)")
    p.add_argument("--weights", default=None, help='budget shares per phase, e.g. "ab=0.2,forward=0.15" '
                   "(the others keep theirs; shares of the phases run are renormalised)")
    p.add_argument("--cases", default=None, help="comma list of case names to keep, or case families "
                   '(no " B=" suffix: every batch size, e.g. "anchor-to-all"); default: all')
    p.add_argument("--ab-kernels", default=None, help="ab phase: comma list of kernel variants to time instead "
                   "of the phase's own (names in bench_ab.VARIANT_KNOBS, the opt-in ones included)")
    p.add_argument("--variants", default=None, help="comma list among fp32,bf16-autocast,bf16-cast,fp32-tf32")
    p.add_argument("--budget-s", type=float, default=None, help="wall-clock budget of the whole run "
                   "(default 540 on CUDA, 1500 on CPU)")
    p.add_argument("--warmup-ms", type=float, default=None, help="do_bench warmup (default 25, quick 20)")
    p.add_argument("--rep-ms", type=float, default=None,
                   help="do_bench repetition time (default 100, quick 60; on the CPU, 0 = one run, no warm-up)")
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile of the reference")
    p.add_argument("--compile-cases", default=None,
                   help='"all" or "case:variant,..." to compile (default, in this order: anchor-to-all B=1:'
                   'bf16-autocast, intra-map B=1:fp32, intra-map B=1:bf16-autocast, anchor-to-all B=1:fp32)')
    p.add_argument("--max-compiled", type=int, default=None, help="cap of compiled forward cases "
                   "(default 1 quick, 2 full, 1 on CPU)")
    p.add_argument("--compile-bwd-cases", default=None,
                   help='backward phase: "case:variant,..." to compile instead of its default pairs (B = 3 '
                   'names, e.g. "many agents B=3:fp32")')
    p.add_argument("--max-compiled-bwd", type=int, default=None, help="cap of compiled backward cases "
                   "(default 0 quick, 1 full, 0 on CPU)")
    p.add_argument("--compile-timeout", type=float, default=150.0, help="seconds per compiled item")
    p.add_argument("--item-timeout", type=float, default=90.0, help="seconds per other item")
    p.add_argument("--no-series", action="store_true", help="skip the scaling-series shapes")
    p.add_argument("--no-graph", action="store_true", help="skip the CUDA-graph timing of the fused path")
    p.add_argument("--no-big-index", action="store_true", help="skip the 2**31-offset check shapes")
    p.add_argument("--random-shapes", type=int, default=None, help="random small shapes in the check "
                   "(default 4 quick, 12 full, 3 on CPU)")
    p.add_argument("--interp-max-pairs", type=int, default=800,
                   help="CPU: largest B*M*k run through the Triton interpreter")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: drawn, and recorded)")
    p.add_argument("--resume", action="store_true", help="keep results and progress already in --out")
    p.add_argument("--in-process", action="store_true", help="run phases in this process (debugging)")
    # internal: one phase in a child process
    p.add_argument("--phase", default=None, help=argparse.SUPPRESS)
    p.add_argument("--slug", default=None, help=argparse.SUPPRESS)
    p.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.device is None:
        args.device = "cuda" if _cuda_available() else "cpu"
    cuda = args.device.startswith("cuda")
    if args.budget_s is None:
        args.budget_s = 540.0 if cuda else 1500.0
    if args.warmup_ms is None:
        args.warmup_ms = 20.0 if args.quick else 25.0
    if args.rep_ms is None:
        args.rep_ms = 60.0 if args.quick else 100.0
    if not cuda:
        args.rep_ms = min(args.rep_ms, 200.0)
    if args.max_compiled is None:
        args.max_compiled = (1 if args.quick else 2) if cuda else 1
    if args.random_shapes is None:
        args.random_shapes = (4 if args.quick else 12) if cuda else 3
    if args.seed is None:
        args.seed = int.from_bytes(os.urandom(3), "little")
    return args


def _probe_device() -> Dict:
    """{"cuda": bool, "name": str} from a throw-away process, so that this orchestrating process
    never initialises CUDA (its context would hold device memory for the whole run)."""
    code = ("import json, torch; ok = torch.cuda.is_available(); "
            "print(json.dumps({'cuda': ok, 'name': torch.cuda.get_device_name(0) if ok else 'cpu'}))")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        return json.loads(r.stdout.strip().splitlines()[-1])
    except Exception as exc:  # noqa: BLE001
        print(f"device probe failed ({exc}); assuming cpu", file=sys.stderr, flush=True)
        return {"cuda": False, "name": "cpu"}


_PROBE: Dict = {}


def _cuda_available() -> bool:
    if "cuda" not in _PROBE:
        _PROBE.update(_probe_device())
    return bool(_PROBE["cuda"])


def _device_name(device: str) -> str:
    if not device.startswith("cuda"):
        return "cpu"
    if "name" in _PROBE and _PROBE.get("cuda"):
        return _PROBE["name"]
    import torch

    return torch.cuda.get_device_name(torch.device(device))


def phase_weights(spec: Optional[str]) -> Dict[str, float]:
    """WEIGHTS with the overrides of ``--weights "phase=share,..."``."""
    weights = dict(WEIGHTS)
    for item in filter(None, (spec or "").split(",")):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in weights:
            raise SystemExit(f"--weights: unknown phase {name!r} (phases: {', '.join(PHASES)})")
        try:
            weights[name] = float(value)
        except ValueError:
            raise SystemExit(f"--weights: {item!r} is not phase=number") from None
        if not weights[name] > 0:
            raise SystemExit(f"--weights: the share of {name} must be > 0, got {value}")
    return weights


def _common_argv(args) -> List[str]:
    out = ["--out", str(args.out), "--device", args.device, "--warmup-ms", str(args.warmup_ms),
           "--rep-ms", str(args.rep_ms), "--max-compiled", str(args.max_compiled), "--compile-timeout",
           str(args.compile_timeout), "--item-timeout", str(args.item_timeout), "--random-shapes",
           str(args.random_shapes), "--interp-max-pairs", str(args.interp_max_pairs), "--seed", str(args.seed),
           "--slug", args.slug, "--resume"]
    for flag in ("quick", "no_compile", "no_series", "no_graph", "no_big_index"):
        if getattr(args, flag):
            out.append("--" + flag.replace("_", "-"))
    for opt in ("cases", "variants", "ab_kernels", "compile_cases", "compile_bwd_cases", "max_compiled_bwd"):
        val = getattr(args, opt)
        if val is not None:
            out += ["--" + opt.replace("_", "-"), str(val)]
    return out


# --------------------------------------------------------------------------------------------
# phase: environment and ceilings
# --------------------------------------------------------------------------------------------
def _git_info() -> Dict:
    info = {}
    try:  # read-only queries; the device machine's copy may have no .git
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode == 0:
            info["git_head"] = head.stdout.strip()
            st = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], capture_output=True, text=True,
                                timeout=10)
            info["git_dirty_files"] = len([ln for ln in st.stdout.splitlines() if ln.strip()])
    except Exception:  # noqa: BLE001
        pass
    return info


def _nvidia_smi() -> Optional[str]:
    if shutil.which("nvidia-smi") is None:
        return None
    try:  # query only
        r = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,clocks.sm,clocks.max.sm,clocks.mem,"
                            "power.draw,power.limit,temperature.gpu,utilization.gpu,memory.used",
                            "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
        return r.stdout.strip() or r.stderr.strip()
    except Exception as exc:  # noqa: BLE001
        return f"nvidia-smi failed: {exc}"


def env_meta(ctx) -> Dict:
    import numpy
    import torch

    meta = {
        "device": _device_name(ctx.args.device), "device_kind": ctx.device.type, "slug": ctx.slug,
        "torch": torch.__version__, "cuda": torch.version.cuda, "python": platform.python_version(),
        "numpy": numpy.__version__, "platform": platform.platform(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "quick": ctx.quick, "seed": ctx.args.seed, "triton_interpret": os.environ.get("TRITON_INTERPRET"),
        "allow_tf32_matmul_default": torch.backends.cuda.matmul.allow_tf32,
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
    }
    try:
        import triton

        meta["triton"] = triton.__version__
    except Exception as exc:  # noqa: BLE001
        meta["triton"] = f"not importable: {exc}"
    try:
        import knarpe_kernels

        meta["knarpe_kernels"] = knarpe_kernels.__version__
        meta["knarpe_path"] = str(Path(knarpe_kernels.__file__).parent)
        meta["triton_backward_built"] = (ROOT / "knarpe_kernels" / "triton" / "attention_bwd.py").exists()
    except Exception as exc:  # noqa: BLE001
        meta["knarpe_kernels"] = f"not importable: {exc}"
    if ctx.is_cuda:
        p = torch.cuda.get_device_properties(ctx.device)
        meta.update(sm_count=p.multi_processor_count, capability=f"{p.major}.{p.minor}",
                    total_memory_gib=round(p.total_memory / 2**30, 2),
                    l2_cache_mib=round(getattr(p, "L2_cache_size", 0) / 2**20, 1) or None)
        meta["nvidia_smi"] = _nvidia_smi()
    else:
        meta["cpu_count"] = os.cpu_count()
    meta.update(_git_info())
    return meta


def _sincos_kernels():
    import triton
    import triton.language as tl

    @triton.jit
    def sincos_kernel(x_ptr, out_ptr, n, ITERS: tl.constexpr, BLOCK: tl.constexpr):
        offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        x = tl.load(x_ptr + offs, mask=offs < n, other=0.0)
        acc = tl.zeros([BLOCK], tl.float32)
        for i in range(ITERS):
            a = x + i * 0.37
            acc += tl.cos(a) + tl.sin(a)
        tl.store(out_ptr + offs, acc, mask=offs < n)

    @triton.jit
    def l2_read_kernel(x_ptr, out_ptr, n, REPS: tl.constexpr, BLOCK: tl.constexpr):
        pid = tl.program_id(0)
        nprog = tl.num_programs(0)
        acc = tl.zeros([BLOCK], tl.float32)
        for _ in range(REPS):
            for start in range(pid * BLOCK, n, nprog * BLOCK):
                acc += tl.load(x_ptr + start + tl.arange(0, BLOCK), cache_modifier=".cg")
        tl.store(out_ptr + pid * BLOCK + tl.arange(0, BLOCK), acc)

    return sincos_kernel, l2_read_kernel


def _events_ms(fn, n: int = 5) -> float:
    """Median of n event-timed runs without cache flushing (for cache-resident ceilings)."""
    import statistics

    import torch

    fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(n):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b))
    return statistics.median(times)


def measure_ceilings(ctx) -> Dict:
    import torch

    from benchmarks.bench_forward import bench, err_str

    c: Dict = {}
    dev = ctx.device
    gen = torch.Generator(device=dev)
    gen.manual_seed(1)

    def attempt(name, fn):
        try:
            got = fn()
            c.update(got)
            if not got:
                return
            ctx.log(f"ceiling {name}: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                                    for k, v in c.items() if k.startswith(name)))
        except Exception as exc:  # noqa: BLE001
            c[f"{name}_error"] = err_str(exc)
            ctx.log(f"ceiling {name} failed: {err_str(exc, 200)}")

    def copy():
        n = (1 << 28) if ctx.is_cuda else (1 << 24)  # 1 GiB / 64 MiB of fp32
        x = torch.rand(n, generator=gen, device=dev)
        y = torch.empty_like(x)
        t = bench(ctx, lambda: y.copy_(x))["ms"]
        return {"copy_gbs": 2 * n * 4 / (t * 1e-3) / 1e9, "copy_bytes": 2 * n * 4}

    def l2():
        if not ctx.is_cuda:
            return {}
        _, l2_kernel = _sincos_kernels()
        props = torch.cuda.get_device_properties(dev)
        l2_bytes = getattr(props, "L2_cache_size", 50 << 20) or (50 << 20)
        n = (l2_bytes // 4) // 4 // 4096 * 4096  # a quarter of L2
        x = torch.rand(n, generator=gen, device=dev)
        block, grid, reps = 1024, props.multi_processor_count * 4, 64
        out = torch.empty(grid * block, device=dev)
        t = _events_ms(lambda: l2_kernel[(grid,)](x, out, n, REPS=reps, BLOCK=block, num_warps=4))
        return {"l2_read_gbs": n * 4 * reps / (t * 1e-3) / 1e9, "l2_read_buffer_mib": n * 4 / 2**20}

    def matmul(name, dtype, tf32):
        def run():
            n = 8192 if ctx.is_cuda else 1024
            a = torch.randn(n, n, generator=gen, device=dev).to(dtype)
            b = torch.randn(n, n, generator=gen, device=dev).to(dtype)
            old = torch.backends.cuda.matmul.allow_tf32
            torch.backends.cuda.matmul.allow_tf32 = tf32
            try:
                t = bench(ctx, lambda: a @ b)["ms"]
            finally:
                torch.backends.cuda.matmul.allow_tf32 = old
            return {f"{name}_tflops": 2 * n**3 / (t * 1e-3) / 1e12, f"{name}_n": n}
        return run

    def sincos():
        iters = 64
        if ctx.is_cuda:
            kernel, _ = _sincos_kernels()
            n = 1 << 24
            x = (torch.rand(n, generator=gen, device=dev) * 2 - 1) * 100.0
            out = torch.empty_like(x)
            block = 1024
            t = bench(ctx, lambda: kernel[(triton_cdiv(n, block),)](x, out, n, ITERS=iters, BLOCK=block,
                                                                   num_warps=4))["ms"]
            return {"sincos_gps": n * iters / (t * 1e-3) / 1e9, "sincos_source": "triton tl.sin+tl.cos fp32"}
        n = 1 << 20
        x = (torch.rand(n, generator=gen) * 2 - 1) * 100.0
        t = bench(ctx, lambda: (x.sin(), x.cos()))["ms"]
        return {"sincos_gps": n / (t * 1e-3) / 1e9, "sincos_source": "torch sin+cos (cpu)"}

    attempt("copy", copy)
    attempt("l2", l2)
    attempt("bf16", matmul("bf16", torch.bfloat16, False))
    attempt("fp32", matmul("fp32", torch.float32, False))
    attempt("tf32", matmul("tf32", torch.float32, True))
    attempt("sincos", sincos)
    return c


def triton_cdiv(a: int, b: int) -> int:
    return (a + b - 1) // b


def run_env(ctx) -> None:
    from benchmarks.bench_forward import _atomic_write_json

    meta = env_meta(ctx)
    ctx.log(f"device {meta['device']}, torch {meta['torch']}, triton {meta.get('triton')}, "
            f"SMs {meta.get('sm_count')}, seed {meta['seed']}")
    if meta.get("nvidia_smi"):
        ctx.log(f"nvidia-smi: {meta['nvidia_smi']}")
    env = {"meta": meta, "ceilings": {}}
    path = ctx.out / f"{ctx.slug}-env.json"
    _atomic_write_json(path, env)
    env["ceilings"] = measure_ceilings(ctx)
    _atomic_write_json(path, env)


# --------------------------------------------------------------------------------------------
# phase: correctness
# --------------------------------------------------------------------------------------------
CHECK_BOUNDS = {"fp32": 1e-5, "fp32-tf32": 3e-4, "bf16-autocast": 1e-2, "bf16-cast": 1e-2, "fp64": 1e-10}


def _bound(vname: str) -> float:
    import torch

    if vname == "fp32" and torch.backends.cuda.matmul.allow_tf32:
        return CHECK_BOUNDS["fp32-tf32"]
    return CHECK_BOUNDS[vname]


def _check_variants(ctx):
    import torch

    from benchmarks.bench_forward import Variant

    vs = ctx.variants(headline=True)
    return vs, Variant("fp64", torch.float64, torch.float64, None, False, "fp64_tflops", 8, 8)


def _zero_rows_ok(out, q_invalid) -> Optional[bool]:
    if q_invalid is None:
        return None
    flat = out.reshape(out.shape[0], out.shape[1], -1)
    inv = q_invalid.bool()
    if not bool(inv.any()):
        return True
    return bool((flat[inv] == 0).all())


def check_one(ctx, case, v, scene, module32, dist_limit=None, label: Optional[str] = None) -> List[Dict]:
    """All correctness rows of one (shape, variant): Triton fused and pre-selected vs float64
    reference, reference's own error, neighbour sets of the fused kernel and of knn_select."""
    import torch

    from benchmarks import cases as C
    from benchmarks.bench_forward import Call, compare_knn, rel_err, triton_usable
    from knarpe_kernels import knn_select, reference

    rows: List[Dict] = []
    call = Call(ctx, case, v, scene, module32)
    if v.module_dtype == torch.float64:  # the fp64 path keeps its geometry in fp64 only with fp64 poses
        call.sc = C.scene_to(call.sc, None, torch.float64)
    s = call.sc
    k = case.k
    mod64 = C.module_copy(call.mod_ref, dtype=torch.float64, backend="reference")
    s64 = C.scene_to(s, torch.float64, torch.float64)
    q_ok = ~s["q_invalid"] if s["q_invalid"] is not None else None
    bound = _bound(v.name)

    def ref64(knn):
        with torch.no_grad():
            return mod64(s64["q"], s64["kv"], s64["q_pose"], s64["kv_pose"], knn=knn, q_invalid=s["q_invalid"])

    def att_row(path, out, ref, extra=None):
        e = rel_err(out, ref)
        row = {"kind": "attention", "path": path, "rel_err": e, "bound": bound, "pass": e <= bound,
               "nan": bool(torch.isnan(out).any()), "zero_rows_ok": _zero_rows_ok(out, s["q_invalid"])}
        if row["zero_rows_ok"] is False:
            row["pass"] = False
        if extra:
            row.update(extra)
        return row

    knn_ref = reference.knn_select(s["q_pose"], s["kv_pose"], k, kv_invalid=s["kv_invalid"], dist_limit=dist_limit)
    ref_pre = ref64(knn_ref)
    # the reference backend's own error at this precision (context for the bounds)
    out_r = call.wrap(lambda: call.mod_ref(s["q"], s["kv"], s["q_pose"], s["kv_pose"], knn=knn_ref,
                                           q_invalid=s["q_invalid"]))()
    rr = att_row("reference", out_r, ref_pre)
    rr["pass"] = None  # context only
    rows.append(rr)
    ref_err = rr["rel_err"]

    why = triton_usable(ctx, case)
    if why:
        rows.append({"kind": "attention", "path": "triton", "status": "skipped", "error": why})
        return rows
    import knarpe_kernels.triton.attention_fwd as af

    af.POISON_OUTPUTS = True
    try:
        # fused: selection inside the kernel
        try:
            out_f, knn_f = call.wrap(lambda: call.mod_tri(s["q"], s["kv"], s["q_pose"], s["kv_pose"], k,
                                                          kv_invalid=s["kv_invalid"], q_invalid=s["q_invalid"],
                                                          dist_limit=dist_limit, return_knn=True))()
            rows.append(att_row("fused", out_f, ref64(knn_f), {"ref_err": ref_err}))
            cmp = compare_knn(knn_f[0], knn_f[1], knn_ref[0], knn_ref[1], s["q_pose"], s["kv_pose"], q_ok)
            rows.append({"kind": "knn-set", "path": "fused", **cmp})
        except Exception as exc:  # noqa: BLE001
            _reraise_fatal(exc)
            rows.append({"kind": "attention", "path": "fused", "status": "error", "error": _err(exc), "pass": False})
        # knn_select (the Triton kernel on CUDA)
        try:
            knn_t = knn_select(s["q_pose"], s["kv_pose"], k, kv_invalid=s["kv_invalid"], dist_limit=dist_limit,
                               backend="auto" if ctx.is_cuda else "triton")
            cmp = compare_knn(knn_t[0], knn_t[1], knn_ref[0], knn_ref[1], s["q_pose"], s["kv_pose"])
            rows.append({"kind": "knn-set", "path": "knn_select", **cmp})
        except Exception as exc:  # noqa: BLE001
            _reraise_fatal(exc)
            rows.append({"kind": "knn-set", "path": "knn_select", "status": "error", "error": _err(exc),
                         "pass": False})
        # pre-selected: knn given (kv_invalid and dist_limit passed again: restrict_selection)
        try:
            out_p = call.wrap(lambda: call.mod_tri(s["q"], s["kv"], s["q_pose"], s["kv_pose"], knn=knn_ref,
                                                   kv_invalid=s["kv_invalid"], q_invalid=s["q_invalid"],
                                                   dist_limit=dist_limit))()
            rows.append(att_row("preknn", out_p, ref_pre, {"ref_err": ref_err}))
        except Exception as exc:  # noqa: BLE001
            _reraise_fatal(exc)
            rows.append({"kind": "attention", "path": "preknn", "status": "error", "error": _err(exc),
                         "pass": False})
    finally:
        af.POISON_OUTPUTS = False
    for r in rows:
        r.setdefault("status", "ok")
        if label:
            r["label"] = label
    return rows


def _err(exc):
    from benchmarks.bench_forward import err_str

    return err_str(exc)


def _reraise_fatal(exc):
    from benchmarks.bench_forward import is_fatal_cuda

    if is_fatal_cuda(exc):
        raise exc


def random_configs(n: int, seed: int, cpu: bool) -> List[Dict]:
    rng = random.Random(seed)
    out = []
    d_heads = [16, 32, 64, 128]
    for i in range(n):
        dh = d_heads[i % 4] if not cpu else rng.choice([16, 32])
        H = rng.choice([1, 2, 4]) if dh <= 64 else rng.choice([1, 2])
        if cpu:
            H = rng.choice([1, 2])
        D = dh * H
        d_rpe = rng.choice([8, 24, 64, min(D, 512), min(2 * D, 512)])
        G = rng.choice([1, 6])
        B = rng.choice([1, 2, 3])
        if cpu:
            M, N = rng.randrange(1, 10) | 1, rng.randrange(2, 40)
        else:
            M, N = rng.randrange(1, 300) | 1, rng.randrange(2, 900)
        k = rng.choice([3, 5, 7, 12, 37, 100, 150]) if not cpu else rng.choice([3, 5, 7, 12])
        if i % 4 == 3:  # k > N
            N = rng.randrange(1, 30 if not cpu else 8)
            k = N + rng.randrange(1, 20)
        while k > 2 and k & (k - 1) == 0:
            k += 1
        lim = rng.choice([None, "float", "tensor"])
        out.append(dict(B=B, M=M, N=N, k=k, G=G, D=D, H=H, d_rpe=d_rpe, kv_inv=rng.choice([0.0, 0.1, 0.5]),
                        q_inv=rng.choice([0.0, 0.2]), lim=lim, lim_value=rng.uniform(3.0, 30.0),
                        variant="fp32" if i % 2 == 0 else "bf16-autocast"))
    return out


def run_check(ctx) -> None:
    import torch

    from benchmarks import cases as C
    from benchmarks.bench_forward import VARIANTS, case_fields, case_seed, tf32_state

    ctx.results("check")  # the file exists from the start
    vs, v64 = _check_variants(ctx)
    cases = C.select_cases(ctx.quick, ctx.device.type, include_series=False)
    if ctx.args.cases:
        cases, unmatched = C.pick_cases(cases, ctx.args.cases)
        if unmatched:
            ctx.log(f"check: --cases names no case of this phase: {unmatched}")
    # G > 1 (the tensor-core kernels) first: where the GPU has differed from the interpreter
    # (session 24: fp32 tensor-core dots), and the phase's share may end before the last case
    cases = sorted(cases, key=lambda c: c.G == 1)
    ctx.log(f"check: {len(cases)} cases x {[v.name for v in vs]}, {ctx.args.random_shapes} random shapes")
    for case in cases:
        for v in vs:
            base = {**case_fields(case), "variant": v.name}

            def run(case=case, v=v):
                with tf32_state(v.tf32):
                    scene = C.make_scene(case, ctx.device, seed=case_seed(ctx, case, 3))
                    module = C.make_module(case, ctx.device, seed=ctx.args.seed + 1)
                    rows = check_one(ctx, case, v, scene, module)
                _log_check(ctx, case.name, v.name, rows)
                return rows

            ctx.item(f"{case.name}|{v.name}", "check", base, run, timeout_s=ctx.args.item_timeout)

    # random small shapes
    for i, cfg in enumerate(random_configs(ctx.args.random_shapes, ctx.args.seed + 99, not ctx.is_cuda)):
        extra_fp64 = not ctx.quick and i < 2
        for vname in [cfg["variant"]] + (["fp64"] if extra_fp64 else []):
            v = v64 if vname == "fp64" else VARIANTS[vname]
            case = C.Case(f"random {i}", cfg["B"], cfg["M"], cfg["N"], cfg["k"], cfg["G"], cfg["D"], cfg["H"],
                          cfg["d_rpe"], q_kind="agent", n_map=cfg["N"], headline=False)
            base = {**case_fields(case), "variant": vname, "config": cfg}

            def run(case=case, v=v, cfg=cfg, i=i):
                gen = torch.Generator(device=ctx.device)
                gen.manual_seed(ctx.args.seed + 1000 + i)
                scene = C.make_scene(case, ctx.device, seed=ctx.args.seed + 2000 + i, padding=False)
                B, M, N = case.B, case.M, case.N
                if cfg["kv_inv"] > 0:
                    scene["kv_invalid"] = torch.rand(B, N, generator=gen, device=ctx.device) < cfg["kv_inv"]
                if cfg["q_inv"] > 0:
                    scene["q_invalid"] = torch.rand(B, M, generator=gen, device=ctx.device) < cfg["q_inv"]
                lim = None
                if cfg["lim"] == "float":
                    lim = float(cfg["lim_value"])
                elif cfg["lim"] == "tensor":
                    lim = 3.0 + 27.0 * torch.rand(B, M, generator=gen, device=ctx.device)
                module = C.make_module(case, ctx.device, seed=ctx.args.seed + 3 + i, bias=(i % 3 != 2))
                rows = check_one(ctx, case, v, scene, module, dist_limit=lim)
                _log_check(ctx, case.name + f" [{case.shape_str()} D={case.D} H={case.H} d_rpe={case.d_rpe}]",
                           vname, rows)
                return rows

            ctx.item(f"random {i}|{vname}", "check", base, run, timeout_s=ctx.args.item_timeout)

    if ctx.is_cuda and not ctx.args.no_big_index:
        shapes = [("big-index B=2", 2, 2_200_000), ("big-index B=1", 1, 4_300_000)]
        for name, B, N in shapes[:1] if ctx.quick else shapes:
            for vname in ("fp32",) if ctx.quick else ("fp32", "bf16-autocast"):
                base = {"case": name, "B": B, "N": N, "variant": vname}
                ctx.item(f"{name}|{vname}", "check", base,
                         lambda name=name, B=B, N=N, vname=vname: big_index_check(ctx, name, B, N, VARIANTS[vname]),
                         timeout_s=max(ctx.args.item_timeout, 120))
    ctx.log("check: done")


def _log_check(ctx, name, vname, rows):
    parts = []
    for r in rows:
        if r.get("status") not in (None, "ok"):
            parts.append(f"{r.get('path')}: {r.get('status')} ({str(r.get('error', ''))[:120]})")
        elif r["kind"] == "attention":
            flag = "" if r["pass"] in (None, True) else " FAIL"
            parts.append(f"{r['path']} {r['rel_err']:.2e}{flag}")
        elif r["kind"] == "knn-set":
            parts.append(f"sets[{r['path']}] {'ok' if r['pass'] else 'FAIL'}"
                         + (f" ({r['n_ties']} ties)" if r.get("n_ties") else "")
                         + (f" ({r['n_errors']}/{r['n_queries']} wrong)" if not r["pass"] else ""))
    ctx.log(f"check {name} {vname}: " + "; ".join(parts))


def big_index_check(ctx, name: str, B: int, N: int, v) -> List[Dict]:
    """Offsets past 2**31 elements: kv_proj [B, N, 2D] has B*N*2D > 2**31; the queries sit among
    the last keys (high indices, and batch B-1), so their gathers cross 2**31. The float64
    reference runs on the gathered neighbourhood only (same function, indices remapped)."""
    import torch

    from benchmarks import cases as C
    from benchmarks.bench_forward import compare_knn, rel_err
    from knarpe_kernels import knn_select, reference

    D, H, k, M = 256, 4, 36, 32
    dev = ctx.device
    gen = torch.Generator(device=dev)
    gen.manual_seed(ctx.args.seed + 77)
    case = C.Case(name, B, M, N, k, 1, D, H, 256, q_kind="agent", n_map=N, headline=False)
    n_tail = 20000
    xy = (torch.rand(B, N, 2, generator=gen, device=dev) - 0.5) * 200.0
    xy[:, N - n_tail:] = 150.0 + torch.rand(B, n_tail, 2, generator=gen, device=dev) * 20.0
    kv_pose = torch.cat([xy, (torch.rand(B, N, 1, generator=gen, device=dev) * 2 - 1) * math.pi], -1).contiguous()
    q_xy = 152.0 + torch.rand(B, M, 2, generator=gen, device=dev) * 16.0
    q_pose = torch.cat([q_xy, (torch.rand(B, M, 1, generator=gen, device=dev) * 2 - 1) * math.pi], -1).contiguous()
    kv_invalid = torch.rand(B, N, generator=gen, device=dev) < 0.05
    kv = torch.randn(B, N, D, generator=gen, device=dev)
    q = torch.randn(B, M, D, generator=gen, device=dev)
    module = C.make_module(case, dev, seed=ctx.args.seed + 5)
    scene = dict(q=q, kv=kv, q_pose=q_pose, kv_pose=kv_pose, kv_invalid=kv_invalid, q_invalid=None)
    from benchmarks.bench_forward import Call

    call = Call(ctx, case, v, scene, module)
    s = call.sc
    rows = []
    knn_ref = reference.knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid)
    max_off = int(((knn_ref[0].max() + 1) * 2 * D + (B - 1) * N * 2 * D).item())

    def sub_reference(knn):
        """float64 reference on the union of selected keys of each batch element."""
        idx, masked = knn
        idx = idx.long()
        outs = []
        for b in range(B):
            uniq, inv = torch.unique(idx[b], return_inverse=True)
            kv_b = s["kv"][b:b + 1, uniq].double()
            pose_b = kv_pose[b:b + 1, uniq].double()
            mod64 = C.module_copy(call.mod_ref, dtype=torch.float64)
            with torch.no_grad():
                outs.append(mod64(s["q"][b:b + 1].double(), kv_b, q_pose[b:b + 1].double(), pose_b,
                                  knn=(inv.view(1, M, k), masked[b:b + 1])))
        return torch.cat(outs, 0)

    import knarpe_kernels.triton.attention_fwd as af

    af.POISON_OUTPUTS = True
    try:
        for path in ("fused", "preknn"):
            try:
                if path == "fused":
                    out, knn = call.wrap(lambda: call.mod_tri(s["q"], s["kv"], q_pose, kv_pose, k,
                                                              kv_invalid=kv_invalid, return_knn=True))()
                    cmp = compare_knn(knn[0], knn[1], knn_ref[0], knn_ref[1], q_pose, kv_pose)
                    rows.append({"kind": "knn-set", "path": "fused", **cmp, "status": "ok"})
                else:
                    knn = knn_ref
                    out = call.wrap(lambda: call.mod_tri(s["q"], s["kv"], q_pose, kv_pose, knn=knn_ref))()
                e = rel_err(out, sub_reference(knn))
                bound = _bound(v.name)
                rows.append({"kind": "attention", "path": path, "rel_err": e, "bound": bound, "pass": e <= bound,
                             "nan": bool(torch.isnan(out).any()), "max_offset_elems": max_off, "status": "ok"})
            except Exception as exc:  # noqa: BLE001
                _reraise_fatal(exc)
                rows.append({"kind": "attention", "path": path, "status": "error", "error": _err(exc),
                             "pass": False})
        try:
            knn_t = knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid)
            cmp = compare_knn(knn_t[0], knn_t[1], knn_ref[0], knn_ref[1], q_pose, kv_pose)
            rows.append({"kind": "knn-set", "path": "knn_select", **cmp, "status": "ok"})
        except Exception as exc:  # noqa: BLE001
            _reraise_fatal(exc)
            rows.append({"kind": "knn-set", "path": "knn_select", "status": "error", "error": _err(exc),
                         "pass": False})
    finally:
        af.POISON_OUTPUTS = False
    for r in rows:
        r.update(M=M, k=k, D=D, H=H, G=1, d_rpe=256)
    _log_check(ctx, f"{name} [N={N}, max offset {max_off:.3g} elems, 2^31={2**31:.3g}]", v.name, rows)
    return rows


# --------------------------------------------------------------------------------------------
# the test suite's GPU-only tests (compiled kernels, CUDA graphs, bitwise determinism)
# --------------------------------------------------------------------------------------------
# Most GPU-specific first: the phase's share may end the run part-way (what ran is still reported).
# the gradients against the reference first (session 24's share ended before their G = 6 rows)
GPU_TEST_FILES = ("tests/test_triton_backward.py", "tests/test_large_offsets.py", "tests/test_hptr_graphs.py",
                  "tests/test_ops.py", "tests/test_triton_knn.py", "tests/test_absorbed_keys.py",
                  "tests/test_fp64_poses.py")
TEST_OUTCOMES = ("PASSED", "FAILED", "ERROR", "SKIPPED", "XFAIL", "XPASS")


def outcomes_of_tests(lines: List[str]) -> Dict[str, List[str]]:
    """{outcome: [test ids]} from pytest -v lines ("tests/x.py::test[id] PASSED [ 3%]")."""
    found: Dict[str, List[str]] = {o: [] for o in TEST_OUTCOMES}
    for ln in lines:
        parts = ln.split()
        if len(parts) >= 2 and "::" in parts[0] and parts[1] in found:
            found[parts[1]].append(parts[0])
    return found


def _run_captured(cmd: List[str], env: Dict[str, str], timeout: float):
    """(stdout + stderr, return code or "timeout") of a command run from the repository root."""
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        return proc.stdout + proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout or b""
        return (out.decode() if isinstance(out, bytes) else out), "timeout"


def run_gpu_tests(ctx) -> None:
    """pytest with TRITON_INTERPRET=0 on the files that hold CUDA-only tests; the summary line and
    the failures go to <slug>-gputests.json."""
    if not ctx.is_cuda:
        ctx.log("gputests: CUDA only; skipped")
        return
    # KNARPE_GPU_TEST_FILES (comma list): other files or another order, e.g. what a cut-short run missed
    chosen = [f.strip() for f in os.environ.get("KNARPE_GPU_TEST_FILES", "").split(",") if f.strip()]
    files = [f for f in (chosen or GPU_TEST_FILES) if (ROOT / f).exists()]
    left = ctx.deadline - time.time() if math.isfinite(ctx.deadline) else 600
    # -v: one line per finished test, so a run stopped by the share still says what passed
    cmd = [sys.executable, "-m", "pytest", "-v", "-p", "no:cacheprovider", "--tb=line", "-rfE", "--durations=10",
           *files]
    # KNARPE_GPU_TEST_K: a pytest -k expression, e.g. "cuda or gpu" for the CUDA-only tests of a file
    # whose interpreter-run tests a previous run already passed on the card
    if os.environ.get("KNARPE_GPU_TEST_K", "").strip():
        cmd += ["-k", os.environ["KNARPE_GPU_TEST_K"].strip()]
    # one fixed config per kernel shape: autotuning every test's shape would take the phase's time
    env = dict(os.environ, TRITON_INTERPRET="0", PYTHONUNBUFFERED="1", KNARPE_AUTOTUNE="0",
               KNARPE_REPORT_FAILURES_NOW="1")  # tests/conftest.py: each failure's message at once
    t0 = time.time()
    text, rc = _run_captured(cmd, env, timeout=max(10, left - 5))
    lines = text.strip().splitlines()
    summary = lines[-1] if lines else ""
    failures = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    messages = [ln[len("KNARPE-FAILURE "):] for ln in lines if ln.startswith("KNARPE-FAILURE ")]
    outcomes = outcomes_of_tests(lines)
    if rc == "timeout":  # no pytest summary line: count what finished
        summary = "stopped at the phase's share after " + ", ".join(
            f"{len(ids)} {o.lower()}" for o, ids in outcomes.items() if ids)
        failures += [f"FAILED {t}" for t in outcomes["FAILED"]] + [f"ERROR {t}" for t in outcomes["ERROR"]]
    ctx.log(f"gputests: rc {rc}: {summary}")
    for ln in (messages or failures)[:30]:
        ctx.log("  " + ln[:400])
    from benchmarks.bench_forward import _atomic_write_json

    _atomic_write_json(ctx.out / f"{ctx.slug}-gputests.json",
                       {"files": files, "k": os.environ.get("KNARPE_GPU_TEST_K", "").strip() or None, "rc": rc,
                        "summary": summary, "failures": failures, "messages": messages,
                        "counts": {o: len(ids) for o, ids in outcomes.items()}, "passed": outcomes["PASSED"],
                        "seconds": round(time.time() - t0, 1), "tail": lines[-60:]})


# --------------------------------------------------------------------------------------------
# compute-sanitizer on small calls of every kernel path
# --------------------------------------------------------------------------------------------
SANITIZE_RUNS = (("memcheck", []), ("racecheck", ["--backward-only"]))


def run_sanitize(ctx) -> None:
    """memcheck over benchmarks/sanitize_case.py, racecheck over its backward calls; the error
    counts go to <slug>-sanitize.json."""
    import re

    from benchmarks.bench_forward import _atomic_write_json

    if not ctx.is_cuda:
        ctx.log("sanitize: CUDA only; skipped")
        return
    exe = shutil.which("compute-sanitizer")
    if exe is None and Path("/usr/local/cuda/bin/compute-sanitizer").exists():
        exe = "/usr/local/cuda/bin/compute-sanitizer"
    rows = []
    for tool, extra in SANITIZE_RUNS:
        row = {"tool": tool}
        left = ctx.deadline - time.time() if math.isfinite(ctx.deadline) else 300
        if exe is None:
            row.update(status="unavailable", error="compute-sanitizer not found")
        elif left < 20:
            row.update(status="skipped", error="time budget of the phase used up")
        else:
            cmd = [exe, "--tool", tool, "--error-exitcode", "9", sys.executable, "-m", "benchmarks.sanitize_case",
                   *extra]
            env = dict(os.environ, KNARPE_AUTOTUNE="0", PYTHONUNBUFFERED="1")
            t0 = time.time()
            text, rc = _run_captured(cmd, env, timeout=max(10, left - 5))
            found = re.findall(r"ERROR SUMMARY: (\d+) error", text)
            row.update(status="ok" if rc == 0 else ("timeout" if rc == "timeout" else "errors"), rc=rc,
                       errors=int(found[-1]) if found else None, completed="sanitize case done" in text,
                       seconds=round(time.time() - t0, 1), tail=text.strip().splitlines()[-25:])
        rows.append(row)
        ctx.log(f"sanitize {tool}: {row.get('status')}, errors {row.get('errors')}, "
                f"completed {row.get('completed')} ({row.get('seconds')} s) {row.get('error', '')}")
    _atomic_write_json(ctx.out / f"{ctx.slug}-sanitize.json", {"rows": rows})


# --------------------------------------------------------------------------------------------
# one phase in this process
# --------------------------------------------------------------------------------------------
def run_phase(args) -> int:
    import torch

    from benchmarks.bench_forward import Ctx, FatalCudaError, run_forward, run_knn

    ctx = Ctx(args, args.phase)
    torch.manual_seed(args.seed)
    try:
        if args.phase == "env":
            run_env(ctx)
        elif args.phase == "check":
            run_check(ctx)
        elif args.phase == "forward":
            run_forward(ctx)
        elif args.phase == "knn":
            run_knn(ctx)
        elif args.phase == "sanitize":
            run_sanitize(ctx)
        elif args.phase == "ab":
            from benchmarks.bench_ab import run_ab

            run_ab(ctx)
        elif args.phase == "backward":
            from benchmarks.bench_backward import run_backward

            run_backward(ctx)
        elif args.phase == "gputests":
            run_gpu_tests(ctx)
        elif args.phase == "hptr":
            from benchmarks.bench_hptr import run as run_hptr

            left = ctx.deadline - time.time() if math.isfinite(ctx.deadline) else None
            run_hptr(ctx.out, quick=ctx.quick, device=args.device, budget_s=left)
        else:
            raise ValueError(f"unknown phase {args.phase}")
    except FatalCudaError as exc:
        ctx.log(f"CUDA context broken ({exc}); this phase process exits and is restarted past the item")
        return 3
    finally:
        _log_kernel_fallbacks(ctx)
    return 0


def _log_kernel_fallbacks(ctx) -> None:
    """Kernel variants this phase's calls could not use on this card (a heads kernel the
    compiler refused, a tensor-core variant over the shared memory limit, a core that had to run
    through the torch reference), with the reasons."""
    fwd = sys.modules.get("knarpe_kernels.triton.attention_fwd")
    if fwd is None:
        return
    for (kind, key), why in fwd.HEADS_KERNEL_FAILED.items():
        ctx.log(f"fallback: {kind} heads kernel refused for {key}: {why}")
    for (kind, key, variant), why in fwd.TENSOR_CORE_TOO_BIG.items():
        ctx.log(f"fallback: {kind} tensor-core variant compact={variant[0]} {variant[1]} does not fit for {key}: {why}")
    for (kind, key), why in fwd.TORCH_CORE_FALLBACK.items():
        ctx.log(f"fallback: the {kind} core ran through the torch reference for {key} (no kernel variant fits)")


# --------------------------------------------------------------------------------------------
# the orchestrator
# --------------------------------------------------------------------------------------------
def _say(out: Path, msg: str) -> None:
    line = f"[{time.strftime('%H:%M:%S')} main] {msg}"
    print(line, flush=True)
    with open(out / "gpu_check.log", "a") as f:
        f.write(line + "\n")


def _record_crash(args, phase: str, rc, note: str) -> bool:
    """After a phase process died: record its current item as crashed. True if there was one."""
    from benchmarks.bench_forward import Results, State

    state = State(Path(args.out) / ".state" / f"{phase}.json")
    cur = state.data.get("current")
    if not cur:
        return False
    res = Results(Path(args.out) / f"{args.slug}-{cur['kind']}.json", {})
    res.add({**cur.get("base", {}), "status": "crashed", "error": f"{note} (exit code {rc}) in this item"})
    state.finish(cur["key"])
    return True


def _run_child(args, phase: str, deadline: float, hard_end: float) -> Optional[int]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--phase", phase, "--deadline", f"{deadline:.1f}"]
    cmd += _common_argv(args)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(cmd, env=env, cwd=str(ROOT), start_new_session=True)
    try:
        return proc.wait(timeout=max(5.0, hard_end - time.time()))
    except subprocess.TimeoutExpired:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        return None


def orchestrate(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    t_end = t_start + args.budget_s
    only = [p.strip() for p in args.only.split(",")] if args.only else list(PHASES[1:])
    bad = [p for p in only if p not in PHASES]
    if bad:
        print(f"unknown phases {bad}; choose among {PHASES[1:]}", file=sys.stderr)
        return 2
    phases = ["env"] + [p for p in PHASES[1:] if p in only]
    if args.slug is None:
        from benchmarks.bench_forward import slugify

        if args.device.startswith("cuda") and "name" not in _PROBE:
            _PROBE.update(_probe_device())
        args.slug = slugify(_device_name(args.device))
    if not args.resume:
        shutil.rmtree(out / ".state", ignore_errors=True)
        for p in phases:
            f = out / f"{args.slug}-{p}.json"
            if f.exists():
                f.unlink()
        if (out / "gpu_check.log").exists():
            (out / "gpu_check.log").unlink()
    _say(out, f"knarpe gpu_check: device {args.device} ({args.slug}), phases {phases}, quick={args.quick}, "
              f"budget {args.budget_s:.0f} s, seed {args.seed}, out {out}")
    phase_time = {}
    weights = phase_weights(args.weights)
    reserve = 8.0  # for the final table
    for i, phase in enumerate(phases):
        now = time.time()
        left = t_end - now - reserve
        if left < 5:
            _say(out, f"phase {phase}: skipped (budget used up)")
            phase_time[phase] = "skipped"
            continue
        w_left = sum(weights[p] for p in phases[i:])
        share = left * weights[phase] / w_left
        if phase == "env":
            share = max(share, min(60.0, left))
        deadline = now + share
        hard_end = min(t_end - reserve, deadline + max(30.0, 0.25 * share))
        t0 = time.time()
        restarts = 0
        while True:
            if args.in_process:
                child_args = parse_args(["--phase", phase, "--deadline", f"{deadline:.1f}"] + _common_argv(args))
                rc = run_phase(child_args)
            else:
                rc = _run_child(args, phase, deadline, hard_end)
            if rc == 0:
                break
            note = "phase process timed out and was killed" if rc is None else "phase process died"
            had_item = _record_crash(args, phase, rc, note)
            again = rc is not None and (had_item or rc == 3) and restarts < 3 and time.time() < deadline - 5
            _say(out, f"phase {phase}: {note} (rc {rc}); "
                      + ("restarting past the item" if again else "not restarted"))
            restarts += 1
            if not again:
                break
        phase_time[phase] = round(time.time() - t0, 1)
        _say(out, f"phase {phase}: {phase_time[phase]} s")
    try:
        summary = render_summary(out, args.slug, phase_time, time.time() - t_start)
    except Exception as exc:  # noqa: BLE001 - the run's files are there; say why no table
        import traceback

        summary = f"summary table failed: {exc}\n" + traceback.format_exc()[-2000:]
    (out / "summary.txt").write_text(summary + "\n")
    try:  # the per-(case, precision) ratios as JSON too
        from benchmarks.bench_forward import _atomic_write_json

        summ = forward_summary(_load(out, args.slug, "forward")["rows"], _load(out, args.slug, "check")["rows"])
        for t in summ:
            t.pop("impl", None)
        _atomic_write_json(out / f"{args.slug}-summary.json", {"phase_time_s": phase_time, "forward": summ})
    except Exception as exc:  # noqa: BLE001
        print(f"summary JSON failed: {exc}", flush=True)
    with open(out / "gpu_check.log", "a") as f:
        f.write(summary + "\n")
    print(summary, flush=True)
    return 0


# --------------------------------------------------------------------------------------------
# the final table
# --------------------------------------------------------------------------------------------
def _load_raw(path: Path) -> Optional[Dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _load(out: Path, slug: str, kind: str) -> Dict:
    p = out / f"{slug}-{kind}.json"
    if not p.exists():
        return {"meta": {}, "rows": [], "ceilings": {}}
    try:
        return json.loads(p.read_text())
    except Exception:  # noqa: BLE001
        return {"meta": {}, "rows": [], "ceilings": {}}


def _f(x, fmt="{:.3f}", na="-"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)) or isinstance(x, str):
        return na if not isinstance(x, str) else x
    return fmt.format(x)


def forward_summary(rows: List[Dict], checks: List[Dict]) -> List[Dict]:
    """One line per (case, variant): times of each implementation, ratios, floor, worst error."""
    table: Dict = {}
    for r in rows:
        key = (r.get("case"), r.get("variant"))
        t = table.setdefault(key, {"case": key[0], "variant": key[1], "impl": {}, "headline": r.get("headline"),
                                   "series": r.get("series"), "M": r.get("M"), "B": r.get("B"), "G": r.get("G")})
        if r.get("kind") == "floor":
            t["floor_ms"] = r.get("floor_ms")
            t["floor_bound_by"] = r.get("floor_bound_by")
        elif r.get("kind") == "forward":
            t["impl"][r.get("impl")] = r
    for c in checks:
        if c.get("kind") != "attention" or c.get("path") not in ("fused", "preknn"):
            continue
        t = table.get((c.get("case"), c.get("variant")))
        if t is None:
            continue
        e = c.get("rel_err")
        e = float(e) if isinstance(e, (int, float)) else math.inf
        if c.get("status") not in (None, "ok"):
            e = math.inf
        t["max_err"] = max(t.get("max_err", 0.0), e)
        t["check_fail"] = t.get("check_fail", False) or c.get("pass") is False
    out = []
    for t in table.values():
        def ms(name, key="ms"):
            r = t["impl"].get(name)
            return r.get(key) if r and r.get("status") == "ok" else None

        def mib(name):
            return ms(name, "peak_mib")

        tri, tri_name = ms("triton-fused"), "triton-fused"
        if tri is None and ms("triton-preknn") is not None:
            tri, tri_name = ms("triton-preknn"), "triton-preknn"
        eager, comp = ms("ref-eager"), ms("ref-compiled")
        t.update(ref_eager_ms=eager, ref_compiled_ms=comp, triton_ms=ms("triton-fused"),
                 triton_preknn_ms=ms("triton-preknn"), triton_graph_ms=ms("triton-graph"),
                 ref_graph_ms=ms("ref-graph"), module_graphs_ms=ms("triton-module-graphs"),
                 module_graphs_b2b_ms=ms("triton-module-graphs", "back_to_back_ms"),
                 eager_over_module_graphs=eager / ms("triton-module-graphs")
                 if eager and ms("triton-module-graphs") else None,
                 compiled_over_module_graphs=comp / ms("triton-module-graphs")
                 if comp and ms("triton-module-graphs") else None,
                 graph_ref_over_triton=(ms("ref-graph") / ms("triton-graph"))
                 if ms("ref-graph") and ms("triton-graph") else None,
                 ref_pkg_ms=ms("ref-eager-pkg"), triton_basis=tri_name,
                 eager_over_triton=eager / tri if eager and tri else None,
                 compiled_over_triton=comp / tri if comp and tri else None,
                 ref_eager_mib=mib("ref-eager"), triton_mib=mib(tri_name),
                 mem_ratio=(mib("ref-eager") / mib(tri_name)) if mib("ref-eager") and mib(tri_name) else None,
                 pct_floor=(100.0 * t["floor_ms"] / tri) if t.get("floor_ms") and tri else None,
                 compile_s=(t["impl"].get("ref-compiled") or {}).get("compile_s"))
        out.append(t)
    return out


def render_summary(out: Path, slug: str, phase_time: Dict, total_s: float) -> str:
    env = _load(out, slug, "env")
    meta, ceil = env.get("meta", {}), env.get("ceilings", {})
    check = _load(out, slug, "check")["rows"]
    fwd = _load(out, slug, "forward")["rows"]
    knn = _load(out, slug, "knn")["rows"]
    bwd = _load(out, slug, "backward")["rows"]
    L: List[str] = []
    L.append("=" * 100)
    L.append(f"knarpe gpu_check: {meta.get('device')} | torch {meta.get('torch')} | triton {meta.get('triton')} | "
             f"SMs {meta.get('sm_count')} | {meta.get('date_utc')} | seed {meta.get('seed')}")
    L.append("ceilings (this run): " + ", ".join(x for x in [
        f"copy {_f(ceil.get('copy_gbs'), '{:.0f}')} GB/s", f"L2 read {_f(ceil.get('l2_read_gbs'), '{:.0f}')} GB/s",
        f"bf16 {_f(ceil.get('bf16_tflops'), '{:.0f}')} TF/s", f"fp32 {_f(ceil.get('fp32_tflops'), '{:.1f}')} TF/s",
        f"tf32 {_f(ceil.get('tf32_tflops'), '{:.0f}')} TF/s", f"sincos {_f(ceil.get('sincos_gps'), '{:.0f}')} G/s"]))
    L.append(f"phases (s): {phase_time} | total {total_s:.0f} s")

    # correctness
    att = [c for c in check if c.get("kind") == "attention" and c.get("path") != "reference"]
    sets = [c for c in check if c.get("kind") == "knn-set"]
    grads = [c for c in check if c.get("kind") == "grad-check"]
    others = [c for c in check if c.get("kind") not in ("attention", "knn-set", "grad-check")]
    n_pass = sum(1 for c in att if c.get("pass") is True)
    fails = [c for c in att if c.get("pass") is False or c.get("status") in ("error", "timeout", "crashed")]
    skipped = [c for c in att + others if c.get("status") in ("skipped", "unavailable")]
    item_errors = [c for c in others if c.get("status") not in ("skipped", "unavailable")]
    set_fail = [c for c in sets if c.get("pass") is False]
    set_wrong = [c for c in set_fail if c.get("status", "ok") == "ok"]  # the rest did not finish (error, timeout)
    ties = sum(int(c.get("n_ties") or 0) for c in sets)
    L.append("-" * 100)
    L.append(f"CHECK attention: {n_pass} pass, {len(fails)} fail/error, {len(skipped)} skipped | neighbour sets: "
             f"{sum(1 for c in sets if c.get('pass'))} exact, {len(set_wrong)} wrong ({ties} tie queries), "
             f"{len(set_fail) - len(set_wrong)} not finished | "
             f"grads: {sum(1 for g in grads if g.get('pass'))}/{len(grads)} pass"
             + (f" | {len(item_errors)} whole-item errors" if item_errors else ""))
    worst = {}
    for c in att:
        if c.get("status", "ok") == "ok" and isinstance(c.get("rel_err"), (int, float)):
            worst[c.get("variant")] = max(worst.get(c.get("variant"), 0.0), c["rel_err"])
    if worst:
        L.append("  worst rel err by variant: " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
    for c in (fails + set_fail + item_errors)[:14]:
        what = c.get("path") or c.get("kind") or "item"
        detail = (f"rel err {_f(c.get('rel_err'), '{:.2e}')} > {c.get('bound')}" if c.get("status", "ok") == "ok"
                  and c.get("kind") == "attention" else
                  f"{c.get('n_errors')}/{c.get('n_queries')} queries wrong" if c.get("kind") == "knn-set"
                  and c.get("status", "ok") == "ok" else f"{c.get('status')}: {str(c.get('error', ''))[:150]}")
        L.append(f"  FAIL {c.get('case')} {c.get('variant', '')} {what}: {detail}")
    if len(fails + set_fail + item_errors) > 14:
        L.append(f"  ... {len(fails + set_fail + item_errors) - 14} more in {slug}-check.json")
    cut = [c for c in others if c.get("status") == "skipped"]
    if cut:
        L.append(f"  not finished (the phase's budget): {', '.join(str(c.get('case')) for c in cut[:6])}"
                 + (f" and {len(cut) - 6} more" if len(cut) > 6 else ""))

    # knn
    if knn:
        L.append("-" * 100)
        L.append("KNN alone (ms)                    triton   dense-topk  chunked   dense/triton  sets  peak MiB tri/dense")
        by = {}
        for r in knn:
            by.setdefault(r.get("case"), {})[r.get("impl")] = r
        for name, d in by.items():
            def g(impl, key="ms"):
                r = d.get(impl)
                return r.get(key) if r and r.get("status") == "ok" else None
            tri, den, chk = g("triton"), g("dense-topk"), g("dense-topk-chunked")
            base = den or chk
            agree = [r.get("agree_with_triton", {}).get("pass") for r in d.values() if r.get("agree_with_triton")]
            err = [r for r in d.values() if r.get("status") not in ("ok",)]
            sets_s = "ok" if agree and all(agree) else ("FAIL" if agree else "-")
            note = ("  " + "; ".join(f"{r.get('impl')}: {r.get('status')}" for r in err)) if err else ""
            L.append(f"  {name[:30]:30s} {_f(tri):>8s} {_f(den):>10s} {_f(chk):>8s} {_f(base / tri if base and tri else None, '{:.1f}x'):>12s}"
                     f"  {sets_s:4s} {_f(g('triton', 'peak_mib'), '{:.0f}'):>6s}/{_f(g('dense-topk', 'peak_mib') or g('dense-topk-chunked', 'peak_mib'), '{:.0f}')}{note[:60]}")

    # backward
    if bwd:
        L.append("-" * 100)
        L.append("FWD+BWD (ms)                  variant        ref-eager  ref-comp   triton  tri-det  eager/tri  "
                 "ref-gr  tri-gr  gr r/t  mod-gr  e/mod  b2b tri/mod  MiB ref/tri  note")
        by = {}
        for r in bwd:
            by.setdefault((r.get("case"), r.get("variant")), {})[r.get("impl")] = r
        v23_lines = []
        for (name, vname), d in by.items():
            def g(impl, key="ms"):
                r = d.get(impl)
                return r.get(key) if r and r.get("status") == "ok" else None
            e, cmp_, t, td = g("ref-eager"), g("ref-compiled"), g("triton"), g("triton-det")
            tri = d.get("triton", {})
            note = ""
            if tri.get("status") == "unavailable":
                note = "triton: " + str(tri.get("error", ""))[-70:]
            elif tri.get("status") not in (None, "ok"):
                note = f"triton {tri.get('status')}: {str(tri.get('error', ''))[:60]}"
            elif tri.get("grad_check"):
                gc = tri["grad_check"]
                note = f"grad err {_f(gc.get('max_rel_err'), '{:.1e}')} {'ok' if gc.get('pass') else 'FAIL'}"
                if td is not None:
                    note += f", det repeat {d['triton-det'].get('bitwise_repeatable')}"
            L.append(f"  {name[:28]:28s} {vname:13s} {_f(e):>9s} {_f(cmp_):>9s} {_f(t):>8s} {_f(td):>8s} "
                     f"{_f(e / t if e and t else None, '{:.1f}x'):>9s}  {_f(g('ref-graph')):>6s}  {_f(g('triton-graph')):>6s}  "
                     f"{_f(g('ref-graph') / g('triton-graph') if g('ref-graph') and g('triton-graph') else None, '{:.1f}x'):>6s}  "
                     f"{_f(g('triton-module-graphs')):>6s}  "
                     f"{_f(e / g('triton-module-graphs') if e and g('triton-module-graphs') else None, '{:.1f}x'):>5s}  "
                     f"{_f(g('triton-graph', 'back_to_back_ms')):>5s}/{_f(g('triton-module-graphs', 'back_to_back_ms')):<5s}  "
                     f"{_f(g('ref-eager', 'peak_mib'), '{:.0f}'):>5s}/"
                     f"{_f(g('triton', 'peak_mib'), '{:.0f}'):<5s} {note}")
            r = d.get("triton-graph-v23")
            if r:
                base, got = g("triton-graph"), g("triton-graph-v23")
                if not r.get("group_backward_splits", True):  # the row ran whole lists: the default splits
                    base, got = got, base
                v23_lines.append(
                    f"  v23 (G > 1 backward lists split) {name[:24]} {vname}: graphed whole lists {_f(base)} -> "
                    f"split {_f(got)} ms"
                    + (f" ({base / got:.2f}x)" if base and got else "")
                    + (f", grad err vs its eager {_f(r.get('graph_grad_rel_err_vs_eager'), '{:.1e}')}"
                       if r.get("status") == "ok" else f" [{r.get('status')}: {str(r.get('error', ''))[:60]}]"))
        L.extend(v23_lines)

    var = _load(out, slug, "ab")["rows"]
    if var:
        from benchmarks.bench_ab import format_rows

        L.append("-" * 100)
        L.append("KERNEL VARIANTS (ms; attn = selection given, call = whole call eager, graph = its CUDA-graph replay)")
        L.extend(format_rows(var))

    san = _load_raw(out / f"{slug}-sanitize.json")
    if san:
        L.append("-" * 100)
        L.append("COMPUTE-SANITIZER (benchmarks/sanitize_case.py): " + " | ".join(
            f"{r.get('tool')}: {r.get('status')}, {r.get('errors')} errors, completed {r.get('completed')}"
            for r in san.get("rows", [])))

    gt = _load_raw(out / f"{slug}-gputests.json")
    if gt:
        L.append("-" * 100)
        L.append(f"GPU TESTS (TRITON_INTERPRET=0, {len(gt.get('files', []))} files): rc {gt.get('rc')}: {gt.get('summary')}")
        for ln in gt.get("failures", [])[:8]:
            L.append("  " + ln[:150])
    hp = _load_raw(out / f"{slug}-hptr.json")
    if hp:
        from benchmarks.bench_hptr import format_table

        L.append("-" * 100)
        L.append("HPTR MODEL (benchmarks/bench_hptr.py)")
        L.append(format_table(hp.get("rows", []), hp.get("meta", {})))

    # forward, last
    summ = forward_summary(fwd, check)
    if summ:
        L.append("-" * 100)
        L.append("FORWARD (ms, median)  ref = dense topk + reference; tri = triton fused (p: pre-selected knn); "
                 "modgr = tri on KnarpeAttention(cuda_graphs=True), mg b2b its calls back to back; %floor = floor/tri")
        L.append(f"  {'case':20s} {'dtype':13s} {'ref':>7s} {'comp':>7s} {'tri':>7s} {'preknn':>7s} {'graph':>7s} "
                 f"{'refgr':>7s} {'modgr':>7s} {'mg b2b':>7s} {'ref/tri':>7s} {'cmp/tri':>7s} {'ref/mg':>7s} {'mem x':>6s} "
                 f"{'%floor':>6s} {'max err':>8s}")
        for t in summ:
            if not t.get("headline") and t["variant"] != "bf16-autocast":
                continue
            p = "p" if t.get("triton_basis") == "triton-preknn" else ""
            err = t.get("max_err")
            err_s = _f(err, "{:.1e}") + ("!" if t.get("check_fail") else "")
            tri_s = _f(t.get("triton_ms"))
            if t.get("triton_ms") is None:
                r = t["impl"].get("triton-fused") or {}
                tri_s = {"error": "ERR", "unavailable": "n/a", "skipped": "skip", "timeout": "T/O",
                         "crashed": "CRASH"}.get(r.get("status"), "-")
            L.append(f"  {t['case'][:20]:20s} {t['variant']:13s} {_f(t.get('ref_eager_ms')):>7s} "
                     f"{_f(t.get('ref_compiled_ms')):>7s} {tri_s:>7s} {_f(t.get('triton_preknn_ms')):>7s} "
                     f"{_f(t.get('triton_graph_ms')):>7s} {_f(t.get('ref_graph_ms')):>7s} "
                     f"{_f(t.get('module_graphs_ms')):>7s} {_f(t.get('module_graphs_b2b_ms')):>7s} "
                     f"{_f(t.get('eager_over_triton'), '{:.1f}x') + p:>7s} "
                     f"{_f(t.get('compiled_over_triton'), '{:.1f}x') + (p if t.get('compiled_over_triton') else ''):>7s} "
                     f"{_f(t.get('eager_over_module_graphs'), '{:.1f}x'):>7s} "
                     f"{_f(t.get('mem_ratio'), '{:.1f}x'):>6s} {_f(t.get('pct_floor'), '{:.0f}%'):>6s} {err_s:>8s}")
        errs = [(t["case"], t["variant"], i, r) for t in summ for i, r in t["impl"].items()
                if r.get("status") in ("error", "timeout", "crashed")]
        if errs:
            L.append(f"  {len(errs)} timing errors, e.g. " + " | ".join(
                f"{c} {v} {i}: {str(r.get('root_error') or r.get('error', ''))[:90]}" for c, v, i, r in errs[:3]))
        L.append("  ('!' = a correctness check failed; series-only shapes are listed for bf16-autocast only)")
        profiled = [(t, t["impl"].get("triton-graph") or {}) for t in summ if t.get("headline")]
        profiled = [(t, r) for t, r in profiled if r.get("top_kernels")]
        if profiled:
            L.append("  graph kernels (one replay of the triton graph, torch.profiler): count, device us, the top three")
            for t, r in profiled:
                top = "; ".join(f"{k['name'][:40]} {k['us']:.1f}" for k in r["top_kernels"][:3])
                L.append(f"  {t['case'][:20]:20s} {t['variant']:13s} {r['kernels']:3d} {r['kernel_us']:8.1f}  {top}")
    L.append("=" * 100)
    return "\n".join(L)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.phase:
        return run_phase(args)
    return orchestrate(args)


if __name__ == "__main__":
    sys.exit(main())
