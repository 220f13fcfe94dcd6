"""Host time of eager calls with the Triton kernels stubbed out (CPU, no GPU needed).

    python benchmarks/host_time.py                 # KNARPE layers of the paper's cases + a tiny HPTR model
    python benchmarks/host_time.py --iters 50 --profile enhance-TL
    python benchmarks/host_time.py --count-launches   # kernel launches of one HPTR streaming / training step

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
import contextlib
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


class _NoReplayRunner:
    """A graph runner whose capture runs the call (warm-ups included) and whose replay does
    nothing: what is left of a replayed call is its host work."""

    def __init__(self, device, warmup, pool=None):
        self.warmup = warmup

    def capture(self, run, context, warmup_run=None):
        with context():
            for _ in range(self.warmup):
                (warmup_run or run)()
            return run()

    def replay(self):
        pass

    def pool(self):
        return None


def module_graph_rows(iters: int) -> List[Dict]:
    """Host time of calls replayed by ``KnarpeAttention(cuda_graphs=True)`` (the runner's replay a
    no-op): the signature, the copies in, the autograd node, the copies out; training: forward and
    ``autograd.grad`` of the inputs and parameters (the backward graph's copies and clones)."""
    from benchmarks import cases as C
    from knarpe_kernels import graphed

    saved = graphed.capturable_device, graphed.new_runner
    graphed.capturable_device, graphed.new_runner = (lambda device: None), _NoReplayRunner
    rows = []
    try:
        for name in ("intra-map B=1", "anchor-to-all B=1"):
            case = C.tiny(C.find_case(name))
            scene = C.make_scene(case, device="cpu", seed=0)
            module = C.make_module(case, device="cpu", seed=0, backend="triton")
            module.cuda_graphs = graphed.ModuleGraphs()
            q = scene["q"].detach().clone().requires_grad_(True)
            kv = scene["kv"].detach().clone().requires_grad_(True)
            leaves = [q, kv, *module.parameters()]

            def call(q, kv):
                return module(q, kv, scene["q_pose"], scene["kv_pose"], case.k, kv_invalid=scene["kv_invalid"])

            def inference():
                with torch.no_grad():
                    return call(scene["q"], scene["kv"])

            def training():
                return torch.autograd.grad(call(q, kv).sum(), leaves)

            row = {"what": f"{name} (tiny) through the module's graphs"}
            module.eval()
            row["inference"] = per_call_us(inference, iters)
            module.train()
            row["training"] = per_call_us(training, iters)
            counts = module.cuda_graphs.counts
            if counts["captures"] != 2 or counts["busy"]:
                raise RuntimeError(f"{name}: the timed calls did not all replay: {counts}")
            rows.append(row)
    finally:
        graphed.capturable_device, graphed.new_runner = saved
    return rows


_VIEW_OPS = frozenset((
    "view", "_unsafe_view", "expand", "transpose", "permute", "t", "slice", "select", "unsqueeze", "squeeze",
    "as_strided", "alias", "detach", "split", "unbind", "chunk", "empty", "empty_like", "empty_strided", "reshape",
    "_reshape_alias", "lift_fresh", "split_with_sizes", "unflatten", "flatten", "narrow", "diagonal", "view_as",
    "expand_as"))


@contextlib.contextmanager
def simulated_capture():
    """What a CUDA-graph capture changes for the host code, on the CPU: nothing made now may be
    kept (``may_keep_tensors`` is False in every module that reads it)."""
    import knarpe_kernels.derived as kd
    from knarpe_kernels import ops
    from knarpe_kernels.triton import attention_fwd

    patched = [(m, m.may_keep_tensors) for m in (kd, ops, attention_fwd)]
    for module, _ in patched:
        module.may_keep_tensors = lambda device: False
    try:
        yield
    finally:
        for module, fn in patched:
            module.may_keep_tensors = fn


@contextlib.contextmanager
def cuda_autocast_norms():
    """CPU autocast as CUDA's for layer_norm: in fp32 (CPU autocast keeps the input dtype, so a
    CPU count would miss the casts around each norm that CUDA makes). Undone on exit."""
    lib = torch.library.Library("aten", "IMPL")
    autocast_cpu = torch._C.DispatchKeySet(torch._C.DispatchKey.AutocastCPU)

    def layer_norm_fp32(x, normalized_shape, weight=None, bias=None, eps=1e-5, cudnn_enable=True):
        def up(t):
            return t.float() if t is not None and t.dtype in (torch.bfloat16, torch.float16) else t

        with torch._C._ExcludeDispatchKeyGuard(autocast_cpu):
            return torch.ops.aten.layer_norm(up(x), normalized_shape, up(weight), up(bias), eps, cudnn_enable)

    lib.impl("layer_norm", layer_norm_fp32, "AutocastCPU")
    try:
        yield
    finally:
        lib._destroy()


def count_step_launches(backend: str, precision: str, capture: bool, agents: int = 16, polylines: int = 64) -> Dict:
    """Kernel launches of one HPTR streaming step (WOMD configuration), counted on the CPU:
    every aten op that is not a view or an allocation, plus every Triton launch. ``capture``
    runs the step as a CUDA-graph capture by hptr.graphs sees it (nothing made may be kept,
    weight-derived tensors pinned, autocast's cast cache off); an eager step runs in its own
    autocast context, as ``with torch.autocast(...): session.step(...)`` does (autocast's cache
    then holds nothing from earlier steps). ``weight_casts`` counts the copies made of the model's
    parameters. CPU autocast, with CUDA's fp32 layer_norm (:func:`cuda_autocast_norms`), stands in
    for CUDA's; counts do not depend on the sizes."""
    import collections

    import triton.runtime.interpreter as interpreter
    from torch.utils._python_dispatch import TorchDispatchMode

    import hptr
    import knarpe_kernels.derived as kd
    from benchmarks.bench_hptr import MAP_KEYS, STEP_KEYS, make_scene

    counts: collections.Counter = collections.Counter()

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            # a knarpe custom op is no launch itself: its Triton launches are counted below, and
            # its implementation runs outside this mode
            name = func.__name__.split(".")[0]
            if func.namespace == "aten" and name not in _VIEW_OPS:
                counts["aten"] += 1
                if name == "_to_copy" and args and any(args[0] is p for p in params):
                    counts["weight_casts"] += 1
            return func(*args, **(kwargs or {}))

    inputs = make_scene(agents, polylines, n_tl=8, seed=0)
    model = hptr.HPTR(backend=backend).eval()
    params = list(model.parameters())

    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16", cache_enabled=not capture)

    run = interpreter.InterpretedFunction.run
    interpreter.InterpretedFunction.run = lambda self, *a, **k: counts.update(["triton"])
    pins = kd.DerivedPins()
    try:
        with torch.no_grad(), cuda_autocast_norms():
            with autocast():
                session = model.stream(*(inputs[k] for k in MAP_KEYS))
            args = {k: inputs[k] for k in STEP_KEYS}
            with autocast():
                session.step(**args)  # the warm-up
            counts.clear()
            with contextlib.ExitStack() as stack:
                if capture:
                    stack.enter_context(simulated_capture())
                    stack.enter_context(kd.pinned_for_capture(pins))
                stack.enter_context(autocast())
                stack.enter_context(Count())
                session.step(**args)
    finally:
        interpreter.InterpretedFunction.run = run
    return {"backend": backend, "precision": precision, "mode": "capture" if capture else "eager",
            "aten": counts["aten"], "triton": counts["triton"], "launches": counts["aten"] + counts["triton"],
            "weight_casts": counts["weight_casts"], "pins": len(pins)}


def count_train_launches(backend: str, agents: int = 16, polylines: int = 64) -> Dict:
    """Kernel launches of one fp32 HPTR training step (WOMD configuration, train mode: forward,
    the stand-in loss, backward), counted on the CPU as :func:`count_step_launches` counts
    (aten ops that are not views, Triton launches), forward and backward apart. The second of
    two steps is counted (the first fills the caches); counts do not depend on the sizes.
    Gradients start as None, as ``zero_grad()`` leaves them; the optimizer step is left out
    (CUDA's foreach AdamW is a few launches)."""
    import collections

    import triton.runtime.interpreter as interpreter
    from torch.utils._python_dispatch import TorchDispatchMode

    import hptr
    from benchmarks.bench_hptr import make_scene

    counts: collections.Counter = collections.Counter()
    phase = ["forward"]

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.namespace == "aten" and func.__name__.split(".")[0] not in _VIEW_OPS:
                counts[phase[0] + " aten"] += 1
            return func(*args, **(kwargs or {}))

    inputs = make_scene(agents, polylines, n_tl=8, seed=0)
    model = hptr.HPTR(backend=backend).train()
    run = interpreter.InterpretedFunction.run
    interpreter.InterpretedFunction.run = lambda self, *a, **k: counts.update([phase[0] + " triton"])
    try:
        for _ in range(2):
            counts.clear()
            model.zero_grad(set_to_none=True)
            with Count():
                phase[0] = "forward"
                _, conf, pred = model(**inputs)
                loss = conf.float().square().mean() + pred.float().square().mean()
                phase[0] = "backward"
                loss.backward()
    finally:
        interpreter.InterpretedFunction.run = run
    out = {"backend": backend}
    for ph in ("forward", "backward"):
        out[ph] = {"aten": counts[ph + " aten"], "triton": counts[ph + " triton"],
                   "launches": counts[ph + " aten"] + counts[ph + " triton"]}
    return out


def main(argv=None) -> int:
    from benchmarks import cases as C

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iters", type=int, default=200, help="calls per KNARPE layer timing (HPTR: a tenth)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: like one launching thread)")
    p.add_argument("--no-hptr", action="store_true", help="only the KNARPE layers")
    p.add_argument("--count-launches", action="store_true",
                   help="only count the kernel launches of one HPTR streaming step (both backends, fp32/bf16, "
                        "eager and as captured) and of one fp32 training step")
    p.add_argument("--module-graphs", action="store_true",
                   help="only the host time of calls replayed by KnarpeAttention(cuda_graphs=True), inference and "
                        "training (the replay itself a no-op)")
    p.add_argument("--profile", default=None, metavar="CASE", choices=[c.name for c in C.CASES],
                   help="cProfile one layer case (by name)")
    args = p.parse_args(argv)
    if args.iters < 1:
        p.error(f"--iters must be >= 1, got {args.iters}")
    torch.set_num_threads(args.threads)
    stub_kernels()
    if args.count_launches:
        print("kernel launches of one HPTR streaming step (WOMD configuration; aten ops that are not views + "
              "Triton launches):")
        print(f"  {'backend':10s} {'precision':9s} {'mode':8s} {'launches':>8s} {'aten':>6s} {'triton':>6s} "
              f"{'weight casts':>12s} {'pins':>5s}")
        for backend in ("triton", "reference"):
            for precision in ("fp32", "bf16"):
                for capture in (False, True):
                    r = count_step_launches(backend, precision, capture)
                    print(f"  {backend:10s} {precision:9s} {r['mode']:8s} {r['launches']:8d} {r['aten']:6d} "
                          f"{r['triton']:6d} {r['weight_casts']:12d} {r['pins']:5d}")
        print("kernel launches of one fp32 HPTR training step, eager (forward and stand-in loss / backward):")
        print(f"  {'backend':10s} {'forward':>8s} {'(aten':>6s} {'triton)':>8s} {'backward':>9s} {'(aten':>6s} "
              f"{'triton)':>8s}")
        for backend in ("triton", "reference"):
            r = count_train_launches(backend)
            f, b = r["forward"], r["backward"]
            print(f"  {backend:10s} {f['launches']:8d} {f['aten']:6d} {f['triton']:8d} {b['launches']:9d} "
                  f"{b['aten']:6d} {b['triton']:8d}")
        return 0
    if args.module_graphs:
        print(f"host time per call replayed from the module's graphs, replay stubbed "
              f"({torch.get_num_threads()} thread(s), torch {torch.__version__}):")
        print(f"  {'call':52s} {'inference us':>12s} {'training us':>12s}")
        for r in module_graph_rows(args.iters):
            print(f"  {r['what']:52s} {r['inference']:12.0f} {r['training']:12.0f}")
        return 0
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
