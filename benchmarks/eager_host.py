"""Where an eager KNARPE call spends its host time, on the GPU machine (one short device call).

    python benchmarks/eager_host.py [--cases "intra-map B=1,anchor-to-all B=1"] [--dtype bf16] [--out DIR]

On a GPU an eager layer call of either backend is bound by the host (docs/benchmarks.md: ~1 ms a
triton forward, ~8 ms a triton forward + backward at B = 3, against 0.15 / 0.9 ms replayed from a
CUDA graph). ``host_time.py`` measures that host work on a CPU with the kernels stubbed out, which
leaves out what a real launch costs. This script measures it where it happens:

- host us per call: the time to enqueue ``--iters`` calls back to back, without a synchronisation
  (the GPU work of one call is shorter than its host work, so the queue never fills), and the
  GPU-synchronised time per call beside it;
- the share of that host time spent inside Triton's launch path (``JITFunction.run``, and
  ``Autotuner.run`` around it), counted by wrapping both;
- the cProfile table (by own time) of the triton backend's calls.

Forward (no grad) and forward + backward (the sum of the output) for each case, both backends;
forward + backward also with ``attention_fwd.LAYER_NODE`` off ("triton-autograd-layer": v24's
eager training path, the projections through autograd), in the same process.
Results as JSON under ``--out`` (``eager-host.json``) and the profiles as text beside it.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import time
from pathlib import Path
from typing import Callable, Dict

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


class LaunchTimer:
    """Wraps Triton's launch entry points and adds up the host time spent inside them (nested
    calls, e.g. an autotuner calling its kernel, count once: at the outermost)."""

    def __init__(self):
        self.seconds = 0.0
        self.calls = 0
        self._depth = 0
        self._undo = []

    def _wrap(self, owner, name):
        original = getattr(owner, name)
        timer = self

        def timed(*args, **kwargs):
            timer._depth += 1
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                timer._depth -= 1
                if timer._depth == 0:
                    timer.seconds += time.perf_counter() - t0
                    timer.calls += 1

        setattr(owner, name, timed)
        self._undo.append((owner, name, original))

    def __enter__(self):
        from triton.runtime.autotuner import Autotuner
        from triton.runtime.jit import JITFunction

        self._wrap(JITFunction, "run")
        self._wrap(Autotuner, "run")
        return self

    def __exit__(self, *exc):
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def make_call(case, backend: str, dtype: torch.dtype, backward: bool, device: str) -> Callable[[], object]:
    from benchmarks import cases as C

    scene = C.scene_to(C.make_scene(case, device=device, seed=0), dtype=dtype)
    module = C.module_copy(C.make_module(case, device=device, seed=0, backend=backend), dtype=dtype)
    q = scene["q"].detach().requires_grad_(backward)
    kv = scene["kv"].detach().requires_grad_(backward)

    def call():
        with torch.set_grad_enabled(backward):
            out = module(q, kv, scene["q_pose"], scene["kv_pose"], case.k, kv_invalid=scene["kv_invalid"])
            if backward:
                out.float().sum().backward()
        return out

    return call


def measure(call: Callable[[], object], iters: int) -> Dict[str, float]:
    for _ in range(min(5, iters)):  # compiles, autotunes, fills the caches
        call()
    sync()
    t0 = time.perf_counter()
    with LaunchTimer() as launches:
        for _ in range(iters):
            call()
    host = time.perf_counter() - t0
    sync()
    synced = time.perf_counter() - t0
    return {"host_us": host / iters * 1e6, "synced_us": synced / iters * 1e6,
            "triton_launch_us": launches.seconds / iters * 1e6, "triton_launches": launches.calls / iters}


def profile_text(call: Callable[[], object], iters: int, lines: int) -> str:
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(iters):
        call()
    prof.disable()
    sync()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(lines)
    return buf.getvalue()


def main(argv=None) -> int:
    import triton

    from benchmarks import cases as C
    from benchmarks.demo import cpu_model
    from knarpe_kernels.triton import attention_fwd

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="intra-map B=1,enhance-TL,anchor-to-all B=1")
    p.add_argument("--dtype", default="bf16", choices=sorted(DTYPES))
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--profile-lines", type=int, default=40)
    p.add_argument("--out", default=os.environ.get("OUT", "."))
    p.add_argument("--smoke", action="store_true",
                   help="tiny shapes on the CPU through the interpreter (checks the script, times nothing real; "
                        "the interpreter bypasses Triton's launch path, so it counts no launch)")
    args = p.parse_args(argv)
    if not args.smoke and not torch.cuda.is_available():
        p.error("needs a CUDA device (on a CPU, benchmarks/host_time.py measures the host work; "
                "--smoke checks the script)")
    device = "cpu" if args.smoke else "cuda"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, profiles = [], []
    layer_node = attention_fwd.LAYER_NODE  # restored after the rows that set it
    for name in args.cases.split(","):
        case = C.find_case(name.strip())
        if args.smoke:
            case = C.tiny(case)
        for backward in (False, True):
            # forward + backward also as v24 ran it (LAYER_NODE off: the projections and the output GEMM
            # through autograd around KnarpeCoreValue), beside the layer node, in this process
            variants = ("triton", "triton-autograd-layer", "reference") if backward else ("triton", "reference")
            for backend in variants:
                attention_fwd.LAYER_NODE = backend != "triton-autograd-layer"
                call = make_call(case, "triton" if backend.startswith("triton") else backend, DTYPES[args.dtype],
                                 backward, device)
                row = {"case": case.name, "dtype": args.dtype, "backend": backend,
                       "pass": "forward+backward" if backward else "forward", **measure(call, args.iters)}
                rows.append(row)
                if backend.startswith("triton"):
                    profiles.append(f"==== {case.name} {row['pass']} {args.dtype} {backend}\n"
                                    + profile_text(call, max(1, args.iters // 5), args.profile_lines))
            attention_fwd.LAYER_NODE = layer_node
    meta = {"device": torch.cuda.get_device_name() if device == "cuda" else "cpu (interpreter smoke run)",
            "torch": torch.__version__, "triton": triton.__version__, "cpu": cpu_model()}
    (out / "eager-host.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    (out / "eager-host-profiles.txt").write_text("\n".join(profiles))
    print(f"eager host time per call ({meta['device']}, {meta['cpu']}):")
    print(f"  {'case':20s} {'pass':17s} {'backend':21s} {'host us':>8s} {'synced us':>9s} {'in triton launch':>16s} "
          f"{'launches':>8s}")
    for r in rows:
        print(f"  {r['case']:20s} {r['pass']:17s} {r['backend']:21s} {r['host_us']:8.0f} {r['synced_us']:9.0f} "
              f"{r['triton_launch_us']:16.0f} {r['triton_launches']:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
