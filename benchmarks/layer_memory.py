"""Peak memory of one KNARPE layer's training call (forward + autograd.grad) or inference call
(``--inference``: a no-grad forward, what the forward issue's memory column measures), traced on
any device.

A ``TorchDispatchMode`` sees every tensor an op returns and watches its storage with a weak
reference; after each op it sums the storages still alive. That is what the GPU caching
allocator's ``max_memory_allocated`` counts, less its rounding, so a CPU run (the triton backend
through the Triton interpreter) tells, before a GPU run, where a layer's peak is and what a change
saves. Tensors alive before the call (inputs, parameters, the output gradient) are left out, as
``bench_backward``'s ``peak_mib`` leaves them out.

The interpreter is slow at the forward issue's shapes, so the layer runs at two small token
counts with the same op sequence; every op's live bytes are linear in the number of tokens (the
reference's dense KNN distances, tokens^2, are freed before its peak), and the peak at the full
size is the largest of the extrapolated values:

    python -m benchmarks.layer_memory                        # intra-map B = 3 at 1024 tokens, bf16
    python -m benchmarks.layer_memory --dtype fp32 --top 20  # the 20 largest tensors at the peak
    python -m benchmarks.layer_memory --cuda                 # on a GPU, at full size: measured and traced
    python -m benchmarks.layer_memory --inference --case "intra-map B=1" --dtype fp32
    python -m benchmarks.layer_memory --inference --case "enhance-TL"   # traced once, at full size

The cases whose queries are not the keys (enhance-TL, enhance-agent, anchor-to-all, many agents)
have few queries: they are traced once at full size, ``--tokens`` and ``--small`` aside.

Checked against session 34's H100 runs of bench_backward (intra-map B = 3): reference bf16 617
MiB measured, 620 traced; triton bf16 76 / 75.7, fp32 95 / 95.4 (docs/perf-notes.md, "Session 39").
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import sys
import traceback
from pathlib import Path
from typing import Dict, List, Optional, Tuple

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from torch.multiprocessing.reductions import StorageWeakRef  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

from benchmarks import cases as C  # noqa: E402

_OWN_FILES = ("knarpe_kernels", "hptr")


class LiveBytes(TorchDispatchMode):
    """Bytes of the storages alive after every op, and a label for each storage."""

    def __init__(self, label_frames: bool = True, existing=(), collect: bool = True):
        super().__init__()
        # collect cyclic garbage after every op: the Triton interpreter's launcher keeps a kernel's
        # arguments in a reference cycle (a recursive closure over their storages) until the next
        # collection, which a CUDA launch does not; without it a trace keeps every kernel's
        # buffers alive past their last use (an intra-map B = 3 bf16 peak 63.7 -> ~67 MiB)
        self.collect = collect
        self.existing = {t.untyped_storage().data_ptr() for t in existing}  # alive before: not counted
        self.live: Dict[int, Tuple[StorageWeakRef, int, str]] = {}
        self.timeline: List[int] = []  # live bytes after op i
        self.ops: List[str] = []
        self.snapshots: Dict[int, List[Tuple[int, str]]] = {}
        self.phase = "forward"
        self.label_frames = label_frames
        self.keep: Optional[set] = None  # op indices whose live set to keep

    def _where(self) -> str:
        if not self.label_frames:
            return ""
        for frame in reversed(traceback.extract_stack(limit=30)):
            if any(part in frame.filename for part in _OWN_FILES):
                return f"{Path(frame.filename).name}:{frame.lineno}"
        return ""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in torch.utils._pytree.tree_leaves(out):
            if isinstance(t, torch.Tensor) and t.device.type != "meta":
                storage = t.untyped_storage()
                key = storage.data_ptr()
                if key and key not in self.live and key not in self.existing:
                    label = f"{self.phase} {func.__name__} {list(t.shape)} {str(t.dtype)[6:]} {self._where()}"
                    self.live[key] = (StorageWeakRef(storage), storage.nbytes(), label)
        if self.collect:
            gc.collect()
        for key in [k for k, v in self.live.items() if v[0].expired()]:
            del self.live[key]
        i = len(self.timeline)
        self.timeline.append(sum(v[1] for v in self.live.values()))
        self.ops.append(f"{self.phase} {func.__name__}")
        if self.keep is not None and i in self.keep:
            self.snapshots[i] = sorted(((v[1], v[2]) for v in self.live.values()), reverse=True)
        return out


def peak_mib(call, warm: bool = True) -> float:
    """MiB the CUDA caching allocator's peak rises above what is allocated before one ``call()``
    (after a warm-up call unless ``warm`` is False: compiled kernels and the module's cached
    weights then exist before)."""
    if warm:
        call()
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    result = call()
    torch.cuda.synchronize()
    del result
    return (torch.cuda.max_memory_allocated() - base) / 2**20


def layer_case(name: str, tokens: int) -> C.Case:
    """The forward issue's case ``name``: a self-attention case with ``tokens`` queries and keys;
    the others (a few queries attending to the scene's tokens) as they are, at full size."""
    case = next((c for c in C.CASES if c.name == name), None)
    if case is None:
        raise ValueError(f"case: expected one of {[c.name for c in C.CASES]}, got {name!r}")
    if case.q_kind == "self":
        return dataclasses.replace(case, M=tokens, N=tokens, n_map=tokens, n_tl=0, n_agent=0)
    return case


def scales(name: str) -> bool:
    """Whether the CPU trace runs the case at two small token counts and extrapolates (the
    self-attention cases) or once at full size (the others: their queries are few)."""
    return layer_case(name, 2).q_kind == "self"


def trace_call(case: C.Case, backend: str, dtype: str, keep: Optional[set] = None, seed: int = 0,
               collect: Optional[bool] = None, device: str = "cpu", measure: bool = False,
               training: bool = True):
    """One training call of the layer (after a warm-up call), or with ``training=False`` one no-grad
    forward, traced; ``measure`` (CUDA): the caching allocator's peak of the same call instead, MiB
    above what was allocated before."""
    scene = C.make_scene(case, device, seed=seed + 3)
    module = C.make_module(case, device, seed=seed + 1, backend=backend).train()
    kv = scene["kv"].detach().clone().requires_grad_(True)
    q = kv if scene["q"] is scene["kv"] else scene["q"].detach().clone().requires_grad_(True)
    leaves = ([kv] if q is kv else [q, kv]) + list(module.parameters())
    half = dtype == "bf16"
    g = torch.randn(q.shape, generator=torch.Generator().manual_seed(seed))
    g = g.to(torch.bfloat16 if half else torch.float32)

    def forward():
        with torch.autocast(device, dtype=torch.bfloat16, enabled=half), torch.set_grad_enabled(training):
            return module(q, kv, scene["q_pose"], scene["kv_pose"], case.k, kv_invalid=scene["kv_invalid"],
                          q_invalid=scene["q_invalid"])

    def call():
        out = forward()
        return (out, torch.autograd.grad(out, leaves, g)) if training else out

    g = g.to(device)
    call()  # warm-up: compilation, autotuning, the module's caches (its result freed at once)
    if measure:
        return peak_mib(call, warm=False)
    if collect is None:  # only the interpreter's launches leave cycles behind (LiveBytes)
        collect = backend == "triton" and device == "cpu"
    mode = LiveBytes(label_frames=keep is not None, existing=leaves + [g], collect=collect)
    mode.keep = keep
    gc.freeze()  # what exists now is never garbage here: each collection then scans only the call's objects
    try:
        with mode:
            out = forward()
            if training:
                mode.phase = "backward"
                grads = torch.autograd.grad(out, leaves, g)
                del grads
            del out
    finally:
        gc.unfreeze()
    return mode


def extrapolated_peak(case_name: str, backend: str, dtype: str, tokens: int, small: Tuple[int, int],
                      training: bool = True):
    """(peak MiB at ``tokens``, op index, the two traces): live bytes extrapolated op by op."""
    a, b = (trace_call(layer_case(case_name, n), backend, dtype, training=training) for n in small)
    if a.ops != b.ops:
        raise RuntimeError(f"the op sequences at {small[0]} and {small[1]} tokens differ: cannot extrapolate")
    scale = (tokens - small[0]) / (small[1] - small[0])
    full = [x + (y - x) * scale for x, y in zip(a.timeline, b.timeline)]
    at = max(range(len(full)), key=full.__getitem__)
    return full[at] / 2**20, at, a, b


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--case", default="intra-map B=3")
    parser.add_argument("--tokens", type=int, default=1024)
    parser.add_argument("--small", default="64,128", help="the two token counts traced")
    parser.add_argument("--backend", default="reference,triton")
    parser.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    parser.add_argument("--top", type=int, default=12, help="largest tensors listed at the peak")
    parser.add_argument("--inference", action="store_true", help="a no-grad forward instead of a training call")
    parser.add_argument("--cuda", action="store_true",
                        help="on the GPU at full size instead: max_memory_allocated and the trace")
    args = parser.parse_args(argv)
    if args.cuda and not torch.cuda.is_available():
        parser.error("--cuda needs a CUDA device (without it the trace runs on the CPU)")
    training = not args.inference
    if args.cuda:  # at full size: the caching allocator's peak and this trace's, side by side
        full = layer_case(args.case, args.tokens)
        for backend in args.backend.split(","):
            measured = trace_call(full, backend, args.dtype, device="cuda", measure=True, training=training)
            traced = trace_call(full, backend, args.dtype, device="cuda", training=training)
            peak = max(traced.timeline)
            print(f"{args.case} at {args.tokens} tokens, {backend}, {args.dtype} on {torch.cuda.get_device_name()}: "
                  f"max_memory_allocated {measured:.1f} MiB, traced {peak / 2**20:.1f} MiB "
                  f"(after {traced.ops[traced.timeline.index(peak)]})")
        return
    if "triton" in args.backend:
        os.environ.setdefault("TRITON_INTERPRET", "1")  # read when the kernels are first imported
    small = tuple(int(n) for n in args.small.split(","))
    if not scales(args.case):  # a cross-attention case: one trace at full size
        full = layer_case(args.case, args.tokens)
        for backend in args.backend.split(","):
            traced = trace_call(full, backend, args.dtype, training=training)
            peak = max(traced.timeline)
            at = traced.timeline.index(peak)
            print(f"{args.case} ({full.shape_str()}), {backend}, {args.dtype}: peak {peak / 2**20:.2f} MiB "
                  f"(after op {at}: {traced.ops[at]})")
            if args.top:
                kept = trace_call(full, backend, args.dtype, keep={at}, training=training)
                for nbytes, label in kept.snapshots[at][:args.top]:
                    print(f"  {nbytes / 2**20:7.3f} MiB  {label}")
        return
    for backend in args.backend.split(","):
        peak, at, a, b = extrapolated_peak(args.case, backend, args.dtype, args.tokens, small,
                                           training=training)
        print(f"{args.case} at {args.tokens} tokens, {backend}, {args.dtype}: peak {peak:.1f} MiB "
              f"(after op {at}: {a.ops[at]}; {a.timeline[at] / 2**20:.2f} / {b.timeline[at] / 2**20:.2f} MiB "
              f"at {small[0]} / {small[1]} tokens)")
        if args.top:
            traced = trace_call(layer_case(args.case, small[1]), backend, args.dtype, keep={at},
                                training=training)
            for nbytes, label in traced.snapshots[at][:args.top]:
                per = nbytes * args.tokens / small[1] / 2**20
                print(f"  {nbytes / 2**20:7.3f} MiB at {small[1]} tokens (~{per:6.1f} if per token)  {label}")


if __name__ == "__main__":
    main()
