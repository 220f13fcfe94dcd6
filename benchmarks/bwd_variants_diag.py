"""Each variant of the tensor-core backward kernel alone, against the float64 reference's
autograd, on HPTR shapes: the diagnosis of session 24's fp16 backward error on the H200
(dq ~5e3 where the interpreter gives ~16; docs/perf-notes.md, v10 (4)), and the first GPU
check of the bf16 G = 6 gradients.

    KNARPE_AUTOTUNE=0 python benchmarks/bwd_variants_diag.py [offsets|anchor|map|all] [--budget-s S]   # GPU
    TRITON_INTERPRET=1 python benchmarks/bwd_variants_diag.py anchor                                     # CPU, tiny

"offsets" runs the core (attention_core_forward / _backward) on test_large_offsets' kind of
inputs (randn projections, random neighbours) at its widths; "anchor" and "map" run the
module (KnarpeAttention) at HPTR's.

For each case, dtype (fp16, bf16, fp32), layout (block-diagonal / compact), launch config of
the query kernel (BLOCK_K, warps) and mode (atomics / deterministic), in the priority order
main() gives (until --budget-s runs out): one line with the
rel err of the output and of every gradient (q, kv, each parameter), the largest |dq| and its
reference value, and the number of query rows whose dq is off by more than 1e-2 of the
largest. The fp16 tensor-core backward is turned on (FP16_TENSOR_CORE_BACKWARD); G = 1 cases
run the tensor-core kernels (HEADS_KERNEL off). Writes $OUT/bwd_diag.json if $OUT is set.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch  # noqa: E402
from benchmarks import cases as C  # noqa: E402
from knarpe_kernels.triton import attention_bwd as B  # noqa: E402
from knarpe_kernels.triton import attention_fwd as F  # noqa: E402
from knarpe_kernels.triton.knn import knn_select_triton  # noqa: E402

DEV = "cuda" if torch.cuda.is_available() else "cpu"
TINY = DEV == "cpu"
DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}


def rel_err(a, b):
    a, b = a.detach().double(), b.detach().double()
    if not torch.isfinite(a).all():
        return float("nan")
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def grads(module, q, kv, scene, knn, weights):
    q = q.detach().clone().requires_grad_()
    kv = kv.detach().clone().requires_grad_()
    module.zero_grad(set_to_none=True)
    out = module(q, kv, scene["q_pose"], scene["kv_pose"], knn=knn)
    (out.double() * weights).sum().backward()
    g = {"q": q.grad, "kv": kv.grad}
    g.update({n: p.grad for n, p in module.named_parameters()})
    return out, g


def summary(r):
    """One short line: the full record goes to the JSON file."""
    head = (f"{r['case']} {r['dtype']} compact={r['variant'][0]} BLOCK_K={r['config']['BLOCK_K']} "
            f"w={r['config']['num_warps']} det={r['deterministic']}:")
    if "exc" in r:
        return f"{head} {r['exc']}"
    worst = max(r["grads"], key=lambda n: r["grads"][n] if r["grads"][n] == r["grads"][n] else float("inf"))
    return (f"{head} out {r['out']:.1e} worst grad {worst} {r['grads'][worst]:.1e} (q {r['grads']['q']:.1e}, "
            f"kv {r['grads']['kv']:.1e}) |dq| {r['dq_absmax']:.3g} vs {r['dq_ref_absmax']:.3g}, "
            f"{r['dq_bad_rows']} bad rows, {r['s']} s")


def with_query_config(config):
    """pick_kernel that launches the backward query kernel with ``config`` (jit, no autotune)."""
    original = F.pick_kernel

    def pick(tuned, jit, interpreter_config, fixed_config):
        if jit is B._bwd_query_jit and not TINY:
            return jit, dict(config)
        return original(tuned, jit, interpreter_config, fixed_config)

    return pick


def dq_stats(dq, dq_ref):
    """The largest |dq| (kernel, reference) and the query rows whose dq is off by > 1e-2 of the largest."""
    dq, dq_ref = dq.detach().double(), dq_ref.detach().double()
    off = ((dq - dq_ref).abs().flatten(2).amax(-1) > 1e-2 * dq_ref.abs().max()).flatten()
    return dict(dq_absmax=float(dq.abs().max()), dq_ref_absmax=float(dq_ref.abs().max()), dq_bad_rows=int(off.sum()),
                dq_first_bad=[int(i) for i in off.nonzero()[:8].flatten()])


def run_jobs(label, jobs, deadline, out, prepare, evaluate):
    """jobs: (dtype name, COMPACT, query-kernel config, deterministic), in priority order. Per dtype
    ``prepare(dtype)`` makes the inputs and the reference once; per job, with only that variant and
    config launchable, ``evaluate(prepared, deterministic)`` returns the record's measurements."""
    per_dtype = {}
    for dname, compact, config, deterministic in jobs:
        if time.time() > deadline:
            out.append(dict(case=label, stopped="budget"))
            print(json.dumps(out[-1]), flush=True)
            return
        dtype = DTYPES[dname]
        if dname not in per_dtype:
            per_dtype[dname] = prepare(dtype)
        variant = (compact, F._dot_precision(dtype))
        F.tensor_core_variants = (lambda v: (lambda D, H, dt: (v,)))(variant)  # this variant only
        F.TENSOR_CORE_TOO_BIG.clear()
        B.pick_kernel = with_query_config(config)
        t0 = time.time()
        r = dict(case=label, dtype=dname, variant=list(variant), config=config, deterministic=deterministic)
        try:
            r.update(evaluate(per_dtype[dname], deterministic))
        except Exception as exc:
            r["exc"] = f"{type(exc).__name__}: {str(exc)[:300]}"
        r["s"] = round(time.time() - t0, 1)
        print(summary(r), flush=True)
        out.append(r)


def run(case_name, jobs, deadline, out):
    """The module (KnarpeAttention, training mode) at a case's shape: output and every gradient."""
    case = C.find_case(case_name)
    if TINY:
        case = C.tiny(case)
    scene = C.make_scene(case, device=DEV, seed=1)
    mod = C.make_module(case, device=DEV, seed=1, backend="triton").train()
    with torch.no_grad():
        knn = knn_select_triton(scene["q_pose"], scene["kv_pose"], case.k, kv_invalid=scene["kv_invalid"])
    gen = torch.Generator(device=DEV).manual_seed(7)

    def prepare(dtype):
        fast = C.module_copy(mod, dtype=dtype).train()
        # the reference runs on the low-precision weights and inputs, in float64
        ref = C.module_copy(fast, dtype=torch.float64, backend="reference").train()
        q, kv = scene["q"].to(dtype), scene["kv"].to(dtype)
        with torch.no_grad():
            probe = ref(q.double(), kv.double(), scene["q_pose"], scene["kv_pose"], knn=knn)
        weights = torch.randn(probe.shape, generator=gen, device=DEV, dtype=torch.float64)
        return fast, q, kv, weights, grads(ref, q.double(), kv.double(), scene, knn, weights)

    def evaluate(prepared, deterministic):
        fast, q, kv, weights, (exp_out, exp) = prepared
        torch.use_deterministic_algorithms(deterministic, warn_only=True)
        o, g = grads(fast, q, kv, scene, knn, weights)
        if DEV == "cuda":
            torch.cuda.synchronize()
        return dict(out=rel_err(o, exp_out), grads={n: rel_err(g[n], exp[n]) for n in exp},
                    **dq_stats(g["q"], exp["q"]))

    run_jobs(case_name, jobs, deadline, out, prepare, evaluate)


def core_inputs(G, M, N, K, D, H, d_rpe, dtype, gen, scale=1.0):
    """test_large_offsets' construction at a chosen shape: randn q_scaled, qhat, kv_proj (logits
    of std ~5, not a trained layer's; times ``scale``), distinct random neighbours, ~20% of slots
    masked."""
    q = (torch.randn(1, M, G, D, generator=gen) * scale).to(dtype)
    qhat = (torch.randn(1, M, G, H, d_rpe, generator=gen) * scale).to(dtype)
    kv = (torch.randn(1, N, 2 * D, generator=gen) * scale).to(dtype)
    q_pose, kv_pose = torch.randn(1, M, 3, generator=gen) * 5.0, torch.randn(1, N, 3, generator=gen) * 5.0
    idx = torch.stack([torch.randperm(N, generator=gen)[:K] for _ in range(M)])[None]
    masked = torch.rand(1, M, K, generator=gen) < 0.2
    return [t.to(DEV) for t in (q, qhat, kv, q_pose, kv_pose, idx, masked)]


def run_core(label, G, M, N, K, D, H, d_rpe, jobs, deadline, out):
    """The core forward + backward (attention_core_forward / _backward) against the reference
    core in float64 on the same low-precision inputs; grads of q_scaled, qhat, kv_proj."""
    from knarpe_kernels import reference

    gen = torch.Generator().manual_seed(11)

    def prepare(dtype):
        inputs = core_inputs(G, M, N, K, D, H, d_rpe, dtype, gen)
        leaves = [t.double().requires_grad_() for t in inputs[:3]]
        z, sigma, lse, kept = reference.attention_core(*leaves, *inputs[3:])
        upstream = [torch.randn(t.shape, generator=gen).to(DEV) for t in (z, sigma, kept)]
        torch.autograd.backward([z, sigma, kept], [t.double() for t in upstream])
        return inputs, upstream, (z.detach(), sigma.detach(), lse.detach()), [t.grad for t in leaves]

    def evaluate(prepared, deterministic):
        (q, qhat, kv, q_pose, kv_pose, idx, masked), (dz, dsigma, dkept), fwd_ref, grads_ref = prepared
        z, sigma, lse, kept, sel_idx, sel_masked = F.attention_core_forward(q, qhat, kv, q_pose, kv_pose, K,
                                                                           knn=(idx, masked))
        dq, dqhat, dkv = B.attention_core_backward(q, qhat, kv, q_pose, kv_pose, sel_idx, sel_masked, lse, z, sigma,
                                                   kept, dz, dsigma, None, dkept, deterministic=deterministic)
        if DEV == "cuda":
            torch.cuda.synchronize()
        live = torch.isfinite(fwd_ref[2])
        return dict(out=max(rel_err(a, b) for a, b in zip((z, sigma), fwd_ref[:2])),
                    lse_maxdiff=float((lse.double() - fwd_ref[2])[live].abs().max()),
                    grads={n: rel_err(g, e) for n, g, e in zip(("q", "qhat", "kv"), (dq, dqhat, dkv), grads_ref)},
                    **dq_stats(dq, grads_ref[0]))

    run_jobs(label, jobs, deadline, out, prepare, evaluate)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("which", nargs="?", default="all", choices=["offsets", "anchor", "map", "all"])
    p.add_argument("--budget-s", type=float, default=300.0)
    p.add_argument("--dtypes", default="fp16,bf16,fp32", help="comma list among fp16, bf16, fp32")
    args = p.parse_args()
    deadline = time.time() + args.budget_s
    B.FP16_TENSOR_CORE_BACKWARD = True
    F.HEADS_KERNEL = False
    dtypes = args.dtypes.split(",")
    if TINY:
        configs = [dict(BLOCK_K=16, num_warps=4)]  # the interpreter's one config
    else:
        configs = [dict(BLOCK_K=32, num_warps=8, num_stages=1), dict(BLOCK_K=64, num_warps=8, num_stages=1),
                   dict(BLOCK_K=32, num_warps=4, num_stages=1)]
    # what session 24 left open first: each dtype in both layouts at the fixed config, then the
    # deterministic mode, then the other configs for the 16-bit dtypes
    jobs = [(d, compact, configs[0], False) for d in dtypes for compact in (False, True)]
    jobs += [(d, False, configs[0], True) for d in dtypes if d != "fp32"]
    jobs += [(d, False, c, False) for c in configs[1:] for d in dtypes if d != "fp32"]
    out = []
    if args.which in ("offsets", "all"):
        # test_large_offsets' widths (D = 128, 4 heads, d_rpe = 16), where session 24 saw the fp16
        # G = 6 backward fail. (M, N, k): the test's own small shape (3 queries over its ~39
        # distinct rows, k = 13) with every job, then bigger ones, k = 360 too, with the first jobs
        shapes = [(3, 40, 13)] if TINY else [(3, 40, 13), (64, 1128, 13), (64, 1128, 360)]
        first = [j for j in jobs if not j[3] and j[2] is configs[0]]
        for i, (m, n, K) in enumerate(shapes):
            run_core(f"core G=6 D=128 d_rpe=16 M={m} N={n} k={K}", 6, m, n, K, 32 if TINY else 128,
                     2 if TINY else 4, 16, jobs if i == 0 else first, deadline, out)
    if args.which in ("anchor", "all"):
        run("anchor-to-all B=1", jobs, deadline, out)
    if args.which in ("map", "all"):
        run("intra-map B=1", [j for j in jobs if j[2] is configs[0] and not j[3]], deadline, out)
    save_under_out("bwd_diag.json", out)


def save_under_out(name, records):
    """Write ``records`` as $OUT/``name`` (JSON) when $OUT is set, creating the folder."""
    if os.environ.get("OUT"):
        os.makedirs(os.environ["OUT"], exist_ok=True)
        with open(os.path.join(os.environ["OUT"], name), "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
