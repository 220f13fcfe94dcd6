"""Host time of eager calls with the Triton kernels stubbed out (CPU, no GPU needed).

    python benchmarks/host_time.py                 # KNARPE layers of the paper's cases + a tiny HPTR model
    python benchmarks/host_time.py --iters 50 --profile enhance-TL

What it measures: the Python and aten work around the kernels of one eager inference call
(argument checks, backend choice, projections, launch set-up, epilogue), which bounds how fast an
eager call can be whatever the kernels do. It runs the Triton backend through the interpreter
with ``InterpretedFunction.run`` replaced by a no-op, so the kernels themselves cost nothing and
write nothing (outputs are garbage; only time is reported). Shapes are small (``cases.tiny``)
so the aten work on the CPU stays close to the cost of launching it on a GPU; the reference
backend runs the same shapes for comparison. The numbers are this CPU's: the GPU machine's host
is faster or slower, and a CUDA launch costs a few microseconds more than a small CPU op.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

os.environ["TRITON_INTERPRET"] = "1"  # before triton is imported
if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

LAYER_CASES = ("intra-map B=1", "enhance-TL", "enhance-agent", "anchor-to-all B=1")


def stub_kernels() -> None:
    """Make every Triton kernel launch a no-op (the interpreter's entry point)."""
    import triton.runtime.interpreter as interpreter

    interpreter.InterpretedFunction.run = lambda self, *args, **kwargs: None


def per_call_us(fn: Callable[[], object], iters: int) -> float:
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters * 1e6


def layer_call(name: str, backend: str) -> Callable[[], object]:
    """One eager inference call of the tiny version of benchmark case ``name``."""
    from benchmarks import cases as C

    case = C.tiny(C.find_case(name))
    scene = C.make_scene(case, device="cpu", seed=0)
    module = C.make_module(case, device="cpu", seed=0, backend=backend)

    def call():
        with torch.no_grad():
            return module(scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], case.k,
                          kv_invalid=scene["kv_invalid"])

    return call


def layer_rows(iters: int) -> List[Dict]:
    rows = []
    for name in LAYER_CASES:
        row = {"what": f"KnarpeAttention {name} (tiny)"}
        for backend in ("triton", "reference"):
            row[backend] = per_call_us(layer_call(name, backend), iters)
        rows.append(row)
    return rows


def hptr_rows(iters: int) -> List[Dict]:
    import hptr
    from benchmarks.bench_hptr import MAP_KEYS, STEP_KEYS, TINY_MODEL, make_scene

    inputs = make_scene(8, 32, n_tl=4, seed=0)
    offline, step = {"what": "HPTR forward (tiny model, 8 agents, 32 polylines)"}, {"what": "HPTR stream step"}
    for backend in ("triton", "reference"):
        model = hptr.HPTR(backend=backend, **TINY_MODEL).eval()
        with torch.no_grad():
            offline[backend] = per_call_us(lambda: model(**inputs), max(3, iters // 10))
            session = model.stream(*(inputs[k] for k in MAP_KEYS))
            args = {k: inputs[k] for k in STEP_KEYS}
            step[backend] = per_call_us(lambda: session.step(**args), max(3, iters // 10))
    return [offline, step]


def main(argv=None) -> int:
    from benchmarks import cases as C

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iters", type=int, default=200, help="calls per KNARPE layer timing (HPTR: a tenth)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: like one launching thread)")
    p.add_argument("--no-hptr", action="store_true", help="only the KNARPE layers")
    p.add_argument("--profile", default=None, metavar="CASE", choices=[c.name for c in C.CASES],
                   help="cProfile one layer case (by name)")
    args = p.parse_args(argv)
    if args.iters < 1:
        p.error(f"--iters must be >= 1, got {args.iters}")
    torch.set_num_threads(args.threads)
    stub_kernels()
    rows = layer_rows(args.iters) + ([] if args.no_hptr else hptr_rows(args.iters))
    print(f"host time per eager inference call, kernels stubbed ({torch.get_num_threads()} thread(s), "
          f"torch {torch.__version__}):")
    print(f"  {'call':52s} {'triton us':>10s} {'reference us':>13s}")
    for r in rows:
        print(f"  {r['what']:52s} {r['triton']:10.0f} {r['reference']:13.0f}")
    if args.profile:
        import cProfile
        import pstats

        call = layer_call(args.profile, "triton")
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(args.iters):
            call()
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
