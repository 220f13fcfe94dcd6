"""Which property of a launch makes the 16-bit tensor-core forward wrong on the GPU.

Session 26 (H200, triton 3.6): on test_large_offsets' construction (D = 128, 4 heads, d_rpe =
16, randn projections) the G = 6 core forward gave rel err 0.67-1.0 in fp16 and bf16, in both
layouts (benchmarks/bwd_variants_diag.py offsets), while at HPTR's shape (D = 256, d_rpe = 256)
and in test_grads_match_reference (D = 32, 2 heads, d_rpe = 32) it was right, and the interpreter
gives 2e-4 on the same inputs. The compiled kernels (benchmarks/compile_report.py, sm_90) point
at one dot shape: the 16-deep dots over the 16-column encoding, whose operands Triton 3.6 gives
kWidth 8 (the encoding is converted in registers); every failing configuration seen on a GPU has
one, no passing one does. The kernels now pad the encoding to 32 columns (RPE_U_PAD_MIN = 16).
This sweep tests that on the card: the base case is the old padding (u_pad_min = 8, expected
wrong), and each job changes one thing from it (encoding width, head width, G, input scale,
launch config, the padding, fp32-fed dots), reporting the core forward's rel err against the
float64 reference on the same 16-bit inputs and how many (query, group, head) rows are off.

    python benchmarks/fwd16_diag.py [--budget-s S] [--backward]   # GPU (sets KNARPE_AUTOTUNE=0)
    TRITON_INTERPRET=1 python benchmarks/fwd16_diag.py --tiny                       # CPU

With ``--backward`` each job also runs the core backward (atomics) and reports its worst
gradient rel err. Writes $OUT/fwd16_diag.json if $OUT is set; one line per job.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch  # noqa: E402
from benchmarks.bwd_variants_diag import core_inputs, rel_err, save_under_out, with_query_config  # noqa: E402
from knarpe_kernels import reference  # noqa: E402
from knarpe_kernels.triton import attention_bwd as B  # noqa: E402
from knarpe_kernels.triton import attention_fwd as F  # noqa: E402

DEV = "cuda" if torch.cuda.is_available() else "cpu"
DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16}
BASE = dict(G=6, D=128, H=4, d_rpe=16, M=64, N=1128, k=13, scale=1.0, dtype="bf16", compact=False,
            block_k=32, warps=8, u_pad_min=8, upcast=False, rows_min=16)


def jobs(tiny: bool):
    """(name, changes from BASE) in priority order."""
    if tiny:
        base = dict(D=32, H=2, M=5, N=40, block_k=16, warps=4)
        return [("base", base), ("d_rpe32", dict(base, d_rpe=32)), ("u_pad16", dict(base, u_pad_min=16)),
                ("upcast", dict(base, upcast=True))]
    return [
        ("base", {}),  # the old padding: expected wrong
        ("u_pad16", dict(u_pad_min=16)),  # the same d_rpe = 16, its encoding padded to 32 columns (the fix)
        ("fp16", dict(dtype="fp16")),
        ("fp16_u_pad16", dict(dtype="fp16", u_pad_min=16)),
        ("compact_u_pad16", dict(compact=True, u_pad_min=16)),
        ("d_rpe8", dict(d_rpe=8)),
        ("d_rpe8_u_pad16", dict(d_rpe=8, u_pad_min=16)),
        ("G1_u_pad16", dict(G=1, u_pad_min=16)),
        ("upcast", dict(upcast=True)),
        ("d_rpe32", dict(d_rpe=32)),
        ("scale0.25", dict(scale=0.25)),
        ("compact", dict(compact=True)),
        ("D64_dh16_d_rpe32", dict(D=64, d_rpe=32)),
        ("G1", dict(G=1)),
        ("block_k64", dict(block_k=64)),
        ("warps4", dict(warps=4)),
        ("rows64", dict(rows_min=64)),
        ("d_rpe24", dict(d_rpe=24)),
    ]


def configure(c):
    """Only the job's layout and launch config are launchable; padding and upcast knobs set."""
    variant = (c["compact"], F._dot_precision(DTYPES[c["dtype"]]))
    F.tensor_core_variants = lambda D, H, dt: (variant,)
    F.TENSOR_CORE_TOO_BIG.clear()
    F.TORCH_CORE_FALLBACK.clear()  # run_job reports whether the job fell back to the torch core
    F.HEADS_KERNEL = False
    F.RPE_U_PAD_MIN = c["u_pad_min"]
    F.UPCAST_16BIT_DOTS = c["upcast"]
    rows_min = c["rows_min"]
    F.rows_pad = lambda G, H, dtype: max(rows_min, F._next_pow2(G * H))
    config = dict(BLOCK_K=c["block_k"], num_warps=c["warps"])
    F.fixed_fwd_config = lambda dtype, wide=False: dict(config)  # (v37's wide flag: the job's config either way)
    B.pick_kernel = with_query_config(dict(config, num_stages=1))


def run_job(c, gen, backward):
    q, qhat, kv, q_pose, kv_pose, idx, masked = core_inputs(c["G"], c["M"], c["N"], c["k"], c["D"], c["H"],
                                                            c["d_rpe"], DTYPES[c["dtype"]], gen, c["scale"])
    leaves = [t.double().requires_grad_() for t in (q, qhat, kv)]
    z_ref, s_ref, lse_ref, kept_ref = reference.attention_core(*leaves, q_pose, kv_pose, idx, masked)
    configure(c)
    z, sigma, lse, kept, sel_idx, sel_masked = F.attention_core_forward(q, qhat, kv, q_pose, kv_pose, c["k"],
                                                                       knn=(idx, masked))
    if DEV == "cuda":
        torch.cuda.synchronize()
    zd, zr = z.double(), z_ref.detach()
    # a (query, group, head) row is off when its z columns of that head differ by > 1e-2 of |z|max
    H, dh = c["H"], c["D"] // c["H"]
    diff = (zd - zr).abs().view(*z.shape[:3], H, dh).amax(-1)
    r = dict(z=rel_err(z, zr), sigma=rel_err(sigma, s_ref.detach()),
             lse=float((lse.double() - lse_ref.detach()).nan_to_num(0.0, 0.0, 0.0).abs().max()),
             bad_rows=int((diff > 1e-2 * zr.abs().max()).sum()), rows=int(diff.numel()),
             bad_by_head=[int(v) for v in (diff > 1e-2 * zr.abs().max()).sum((0, 1, 2)).tolist()])
    # a variant that does not fit the GPU computes the core with the torch reference: not a kernel result
    r["torch_core"] = sorted(kind for kind, _ in F.TORCH_CORE_FALLBACK)
    if backward:
        gen_up = torch.Generator().manual_seed(5)
        up = [torch.randn(t.shape, generator=gen_up).to(DEV) for t in (z_ref, s_ref, kept_ref)]
        torch.autograd.backward([z_ref, s_ref, kept_ref], [t.double() for t in up])
        dq, dqhat, dkv = B.attention_core_backward(q, qhat, kv, q_pose, kv_pose, sel_idx, sel_masked, lse, z, sigma,
                                                   kept, up[0], up[1], None, up[2], deterministic=False)
        if DEV == "cuda":
            torch.cuda.synchronize()
        r["grads"] = {n: rel_err(g, l.grad) for n, g, l in zip(("q", "qhat", "kv"), (dq, dqhat, dkv), leaves)}
        r["torch_core"] = sorted(kind for kind, _ in F.TORCH_CORE_FALLBACK)
    return r


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--budget-s", type=float, default=300.0)
    p.add_argument("--backward", action="store_true")
    p.add_argument("--tiny", action="store_true", help="interpreter-sized shapes (CPU)")
    args = p.parse_args()
    deadline = time.time() + args.budget_s
    os.environ["KNARPE_AUTOTUNE"] = "0"  # each job's own launch config, forward (fixed_fwd_config) and backward
    B.FP16_TENSOR_CORE_BACKWARD = True
    out = []
    for name, change in jobs(args.tiny or DEV == "cpu"):
        if time.time() > deadline:
            out.append(dict(job=name, stopped="budget"))
            print(json.dumps(out[-1]), flush=True)
            break
        c = dict(BASE, **change)
        t0 = time.time()
        r = dict(job=name, case=c)
        try:
            r.update(run_job(c, torch.Generator().manual_seed(11), args.backward))
        except Exception as exc:
            r["exc"] = f"{type(exc).__name__}: {str(exc)[:300]}"
        r["s"] = round(time.time() - t0, 1)
        out.append(r)
        if "exc" in r:
            print(f"{name:18s} {r['exc']}", flush=True)
        else:
            g = "" if "grads" not in r else " grads " + " ".join(f"{n} {v:.1e}" for n, v in r["grads"].items())
            g += f" TORCH CORE {r['torch_core']}" if r["torch_core"] else ""
            print(f"{name:18s} z {r['z']:.1e} sigma {r['sigma']:.1e} lse {r['lse']:.1e} bad rows "
                  f"{r['bad_rows']}/{r['rows']} by head {r['bad_by_head']}{g} ({r['s']} s)", flush=True)
    save_under_out("fwd16_diag.json", out)


if __name__ == "__main__":
    main()
