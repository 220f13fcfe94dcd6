"""Forward + backward timings (training step of one layer) and the gradient check.

Run through the GPU check (``python benchmarks/gpu_check.py --out OUT --only backward``);
``python benchmarks/bench_backward.py --out OUT [--quick]`` is the same thing.

Per case (the forward cases at B = 3) and precision (fp32, bf16 autocast):

    ref-eager            pure PyTorch forward (dense KNN + reference attention) + autograd
    ref-compiled         the same under torch.compile (compile of forward and backward timed)
    ref-eager-det        ref-eager with torch.use_deterministic_algorithms(True, warn_only=True)
    triton               backend="triton" forward + its fused backward
    triton-det           triton under use_deterministic_algorithms(True, warn_only=True)
    ref-graph            the package's reference backend's step captured in a CUDA graph and
                         replayed (headline cases, CUDA): device time without the host's
    triton-graph         the triton step captured and replayed the same way
    triton-module-graphs the triton module with its own graphs (``ModuleGraphs``, headline cases,
                         CUDA): the step as a user writes it, the module replaying a forward
                         graph inside an autograd node and a backward graph in its backward
    triton-graph-v23     triton-graph with v23 at the setting opposite to the process's (G > 1
                         cases; on by default since session 46, so this row is then whole lists):
                         the G > 1 backward's neighbour lists split over several programs. The
                         row records ``group_backward_splits`` (the setting it ran with)

One step = forward, then ``torch.autograd.grad`` of (out * g).sum() w.r.t. q, kv and every
parameter (nothing accumulates between runs). While the Triton backward is not built the
dispatcher refuses backend="triton" when gradients are needed: those rows say
"unavailable" with the dispatcher's reason. When it is available, its gradients are compared
with a float64 reference on the same neighbour selection (rows of kind "grad-check"), and
every timed path is run twice to record whether its gradients repeat bitwise.
"""

from __future__ import annotations

import contextlib
import sys
from unittest import mock
import time
import warnings
from pathlib import Path
from typing import Dict, List, Optional

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks import cases as C  # noqa: E402
from knarpe_kernels.triton import attention_bwd  # noqa: E402
from benchmarks.bench_forward import (VARIANTS, Call, Ctx, back_to_back, bench, case_fields,  # noqa: E402
                                      case_seed, case_variant_pairs, cleanup, kernel_profile, log_kernel_line,
                                      module_graphs_timings, peak_extra_mib, rel_err, sync, tf32_state,
                                      triton_usable)

GRAD_BOUNDS = {"fp32": 1e-4, "fp32-tf32": 1e-3, "bf16-autocast": 3e-2, "bf16-cast": 3e-2}


def backward_cases(ctx: Ctx) -> List[C.Case]:
    out, seen = [], set()
    for case in C.select_cases(ctx.quick, ctx.device.type, include_series=False):
        if ctx.quick and case.name in ("big map", "many agents") and ctx.device.type == "cuda":
            continue
        c = case.with_batch(3)
        if c.name not in seen:
            seen.add(c.name)
            out.append(c)
    if ctx.args.cases:
        out, unmatched = C.pick_cases(out, ctx.args.cases)
        if unmatched:
            ctx.log(f"backward: --cases names no case of this phase (its cases are the B = 3 ones): {unmatched}")
    return out


@contextlib.contextmanager
def deterministic(on: bool = True):
    old = torch.are_deterministic_algorithms_enabled()
    old_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(on, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(old, warn_only=old_warn)


class Step:
    """One training step of a layer: forward + autograd.grad w.r.t. inputs and parameters."""

    def __init__(self, call: Call, module, forward, g_seed: int = 0):
        self.call = call
        sc = call.sc
        self.self_attn = sc["q"] is sc["kv"]
        self.kv = sc["kv"].detach().clone().requires_grad_(True)
        self.q = self.kv if self.self_attn else sc["q"].detach().clone().requires_grad_(True)
        self.module = module
        self.params = [p for p in module.parameters() if p.requires_grad]
        self.leaves = ([self.kv] if self.self_attn else [self.q, self.kv]) + self.params
        self.forward = forward  # forward(q, kv) -> out
        self.g = None
        self.g_seed = g_seed
        self.graph_safe = False  # True: no autocast weight-cast cache (casts must be the graph's)

    def __call__(self):
        v, dev = self.call.v, self.call.ctx.device.type
        with contextlib.ExitStack() as st:
            if v.autocast is not None:
                st.enter_context(torch.autocast(dev, dtype=v.autocast, cache_enabled=not self.graph_safe))
            out = self.forward(self.q, self.kv)
        if self.g is None:
            gen = torch.Generator(device=out.device)
            gen.manual_seed(self.g_seed)
            self.g = torch.randn(out.shape, generator=gen, device=out.device).to(out.dtype)
        return torch.autograd.grad(out, self.leaves, self.g, allow_unused=True)


def _grads_equal(a, b) -> bool:
    return all((x is None and y is None) or (x is not None and y is not None and torch.equal(x, y))
               for x, y in zip(a, b))


def _timed_step(ctx: Ctx, step: Step, det: bool = False, compile_first: bool = False) -> Dict:
    row: Dict = {"status": "ok"}
    with contextlib.ExitStack() as st:
        if det:
            st.enter_context(deterministic(True))
        caught = st.enter_context(warnings.catch_warnings(record=True))
        warnings.simplefilter("always")
        sync(ctx)
        t0 = time.perf_counter()
        g1 = step()
        sync(ctx)
        row["compile_s" if compile_first else "first_call_s"] = time.perf_counter() - t0
        row.update(bench(ctx, step))
        row["peak_mib"] = peak_extra_mib(ctx, step)
        g2 = step()
        row["bitwise_repeatable"] = _grads_equal(g1, g2)
        msgs = sorted({str(w.message).split("\n")[0][:200] for w in caught})
        if msgs:
            row["warnings"] = msgs[:4]
    return row


def _graphed_step(ctx: Ctx, step: Step, backend: str) -> Dict:
    """The step (forward + autograd.grad) captured as one CUDA graph and replayed; its gradients
    are the graph's static outputs, checked against an eager step's (same inputs, same g)."""
    from benchmarks.bench_forward import capture_graph

    step.graph_safe = True
    want = step()
    graph = capture_graph(step)
    got = graph.static_output
    row: Dict = {"status": "ok", "backend": backend}
    row.update(bench(ctx, graph.refresh_and_replay))
    row.update(back_to_back(ctx, graph.refresh_and_replay))
    row.update(kernel_profile(ctx, graph.refresh_and_replay))
    graph.refresh_and_replay()
    sync(ctx)
    errs = [rel_err(a, b) for a, b in zip(got, want) if a is not None and b is not None]
    row["graph_grad_rel_err_vs_eager"] = max(errs) if errs else None
    return row


def _module_graphs_step(ctx: Ctx, call: Call, module_step) -> Dict:
    """A copy of the triton module with its own graphs (``ModuleGraphs``), stepped as a user
    steps it: the first step runs eagerly, the second captures the forward and backward graphs
    (both timed as ``first_call_s`` / ``capture_s``), the timed steps replay them
    (``module_graphs_timings``; ``graph_reserved_mib`` here also holds the saved tensors and the
    gradients). Gradients are compared with the eager triton step's on the same inputs and output
    gradient."""
    from knarpe_kernels.graphed import ModuleGraphs

    mod = C.module_copy(call.mod_tri)
    mod.cuda_graphs = ModuleGraphs()
    mod.train()
    step, eager = module_step(mod), module_step(call.mod_tri)
    row = module_graphs_timings(ctx, step)
    got, want = step(), eager()
    sync(ctx)
    errs = [rel_err(a, b) for a, b in zip(got, want) if a is not None and b is not None]
    row["graph_grad_rel_err_vs_eager"] = max(errs) if errs else None
    row["graph_counts"] = dict(mod.cuda_graphs.counts)
    if not row["graph_counts"]["replays"] or row["graph_counts"]["busy"]:
        row["status"] = "error"
        row["error"] = f"the timed steps did not all replay: {row['graph_counts']}"
    return row


def _reference_grads64(call: Call, knn, step_like: Step):
    """float64 gradients of the reference on the same inputs, selection and output gradient."""
    mod64 = C.module_copy(call.mod_ref, dtype=torch.float64, backend="reference")
    for p in mod64.parameters():
        p.requires_grad_(True)
    sc = call.sc
    kv = sc["kv"].detach().to(torch.float64).requires_grad_(True)
    q = kv if step_like.self_attn else sc["q"].detach().to(torch.float64).requires_grad_(True)
    out = mod64(q, kv, sc["q_pose"].double(), sc["kv_pose"].double(), knn=knn, q_invalid=sc["q_invalid"])
    leaves = ([kv] if step_like.self_attn else [q, kv]) + list(mod64.parameters())
    return torch.autograd.grad(out, leaves, step_like.g.to(torch.float64), allow_unused=True)


def run_backward(ctx: Ctx) -> None:
    ctx.results("backward")  # the file exists from the start
    cases = backward_cases(ctx)
    n_compile = ctx.args.max_compiled_bwd
    if n_compile is None:
        n_compile = 0 if not ctx.is_cuda else (0 if ctx.quick else 1)
    if ctx.args.no_compile:
        n_compile = 0
    compile_pairs = [("anchor-to-all B=3", "bf16-autocast"), ("intra-map B=3", "fp32"),
                     ("intra-map B=3", "bf16-autocast"), ("anchor-to-all B=3", "fp32")][:n_compile]
    if not ctx.is_cuda and n_compile:
        compile_pairs = [(cases[0].name, "fp32")][:n_compile] if cases else []
    if ctx.args.compile_bwd_cases and not ctx.args.no_compile:  # B = 3 names, e.g. "many agents B=3:fp32"
        compile_pairs = case_variant_pairs(ctx.args.compile_bwd_cases)
        unknown = [name for name, _ in compile_pairs if name not in {c.name for c in cases}]
        if unknown:
            raise ValueError(f"--compile-bwd-cases: {unknown} not among this run's backward cases "
                             f"{[c.name for c in cases]}")
    vnames = ["fp32", "bf16-autocast"]
    if ctx.args.variants:  # --variants keeps some of these two (the others have no backward rows)
        vnames = [v for v in vnames if v in ctx.args.variants.split(",")]
    ctx.log(f"backward: {len(cases)} cases, {vnames}, compile {compile_pairs or 'none'}")
    for case in cases:
        for vname in vnames:
            if ctx.remaining() < 2:
                break
            v = VARIANTS[vname]
            base = {**case_fields(case), "variant": vname, "kind": "backward"}
            setup: Dict = {}

            def get_call(case=case, v=v, setup=setup):
                if "call" not in setup:
                    scene = C.make_scene(case, ctx.device, seed=case_seed(ctx, case, 11))
                    module = C.make_module(case, ctx.device, seed=ctx.args.seed)
                    module.train()  # dropout is 0: train() only marks the training setting
                    setup["call"] = Call(ctx, case, v, scene, module,
                                         knn_backend="triton" if (not ctx.is_cuda and ctx.interp) else "auto")
                    setup["call"].mod_ref.train()
                    setup["call"].mod_tri.train()
                return setup["call"]

            impls = ["ref-eager"]
            if (case.name, vname) in compile_pairs:
                impls.append("ref-compiled")
            if not ctx.quick:
                impls.append("ref-eager-det")
            impls += ["triton", "triton-det"]
            if case.headline and ctx.is_cuda and not ctx.args.no_graph:
                impls += ["ref-graph", "triton-graph", "triton-module-graphs"]
                if case.G > 1:  # v23 at the other setting
                    impls.append("triton-graph-v23")
            with tf32_state(v.tf32):
                for impl in impls:
                    def run(impl=impl):
                        call = get_call()
                        s = call.sc

                        def module_step(module):  # the package's module call (either backend)
                            return Step(call, module, lambda q, kv: module(
                                q, kv, s["q_pose"], s["kv_pose"], case.k, kv_invalid=s["kv_invalid"],
                                q_invalid=s["q_invalid"]))

                        if impl == "ref-graph":
                            return _graphed_step(ctx, module_step(call.mod_ref), "reference")
                        if impl.startswith("ref"):
                            pure = call.ref_pure_fn(call.mod_ref)
                            if impl == "ref-compiled":
                                import torch._dynamo

                                torch._dynamo.reset()
                                pure = torch.compile(pure, dynamic=False)
                            step = Step(call, call.mod_ref, lambda q, kv: pure(q, kv, s["q_pose"], s["kv_pose"],
                                                                            s["kv_invalid"], s["q_invalid"]))
                            row = _timed_step(ctx, step, det=impl.endswith("-det"),
                                              compile_first=impl == "ref-compiled")
                            if impl == "ref-compiled":
                                torch._dynamo.reset()
                            return row
                        why = triton_usable(ctx, case)
                        if why:
                            return {"status": "skipped", "error": why}
                        avail = triton_grad_available(call)
                        if avail is not None:
                            return {"status": "unavailable", "error": avail}
                        step = module_step(call.mod_tri)
                        if impl == "triton-graph":
                            return _graphed_step(ctx, step, "triton")
                        if impl == "triton-graph-v23":  # the capture bakes the setting in
                            other = not attention_bwd.GROUP_BACKWARD_SPLITS
                            with mock.patch.object(attention_bwd, "GROUP_BACKWARD_SPLITS", other):
                                return {**_graphed_step(ctx, step, "triton"), "group_backward_splits": other}
                        if impl == "triton-module-graphs":
                            return _module_graphs_step(ctx, call, module_step)
                        row = _timed_step(ctx, step, det=impl == "triton-det")
                        if impl == "triton" and "grad_checked" not in setup:
                            setup["grad_checked"] = True
                            row["grad_check"] = grad_check(ctx, call, vname)
                        return row

                    ctx.log(f"backward {case.name} [{case.shape_str()}] {vname} {impl}")
                    timeout = ctx.args.compile_timeout if impl == "ref-compiled" else ctx.args.item_timeout
                    r = ctx.item(f"{case.name}|{vname}|{impl}", "backward", {**base, "impl": impl}, run,
                                 timeout_s=timeout)
                    if isinstance(r, dict) and r.get("ms") is not None:
                        ctx.log(f"    {r['ms']:.3f} ms" + (f", {r['peak_mib']:.0f} MiB" if r.get("peak_mib") else "")
                                + (f", compile {r['compile_s']:.1f} s" if r.get("compile_s") else ""))
                        log_kernel_line(ctx, r)
                    elif isinstance(r, dict) and r.get("status") in ("unavailable", "skipped"):
                        ctx.log(f"    {r['status']}: {r.get('error', '')[:160]}")
            setup.clear()
            cleanup(ctx)
    ctx.log("backward: done")


def triton_grad_available(call: Call) -> Optional[str]:
    """None when backend='triton' accepts a call that needs gradients, else the dispatcher's reason."""
    from knarpe_kernels.dispatch import explain_backend

    q = call.sc["q"]
    try:
        with torch.enable_grad(), contextlib.ExitStack() as st:
            if call.v.autocast is not None:
                st.enter_context(torch.autocast(call.ctx.device.type, dtype=call.v.autocast))
            choice = explain_backend(q.detach().requires_grad_(True), call.mod_tri, k=call.case.k, needs_grad=True)
        return None if choice.chosen == "triton" else f"dispatcher chose {choice.chosen}"
    except RuntimeError as exc:
        return str(exc)


def grad_check(ctx: Ctx, call: Call, vname: str) -> Dict:
    """Triton gradients (pre-computed reference selection) vs float64 reference gradients."""
    from knarpe_kernels import reference

    s = call.sc
    knn = reference.knn_select(s["q_pose"], s["kv_pose"], call.case.k, kv_invalid=s["kv_invalid"])
    step = Step(call, call.mod_tri, lambda q, kv: call.mod_tri(q, kv, s["q_pose"], s["kv_pose"], knn=knn,
                                                              q_invalid=s["q_invalid"]))
    poisoned = []
    for name in ("attention_fwd", "attention_bwd"):  # unwritten buffer elements show up as NaN
        try:
            mod = __import__(f"knarpe_kernels.triton.{name}", fromlist=["POISON_OUTPUTS"])
            if hasattr(mod, "POISON_OUTPUTS"):
                mod.POISON_OUTPUTS = True
                poisoned.append(mod)
        except Exception:  # noqa: BLE001
            pass
    try:
        grads = step()
    finally:
        for mod in poisoned:
            mod.POISON_OUTPUTS = False
    ref = _reference_grads64(call, knn, step)
    names = (["kv"] if step.self_attn else ["q", "kv"]) + [n for n, p in call.mod_tri.named_parameters()
                                                          if p.requires_grad]
    errs = {}
    for name, a, b in zip(names, grads, ref):
        if b is None:
            continue
        errs[name] = rel_err(a, b) if a is not None else float("inf")
    worst = max(errs.values()) if errs else float("inf")
    bound = GRAD_BOUNDS.get(vname, 1e-4)
    row = {"kind": "grad-check", **case_fields(call.case), "variant": vname, "errors": errs, "max_rel_err": worst,
           "bound": bound, "pass": worst <= bound}
    ctx.results("check").add(row)
    return {"max_rel_err": worst, "pass": worst <= bound}


if __name__ == "__main__":
    from benchmarks.gpu_check import main

    argv = sys.argv[1:]
    if "--only" not in argv:
        argv += ["--only", "backward"]
    sys.exit(main(argv))
