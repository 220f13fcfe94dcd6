"""Each (layout, dot precision) variant of the tensor-core forward kernel alone, against the
float64 reference, on HPTR shapes: the diagnosis of session 24's fp32 error on the H200
(docs/perf-notes.md, v10; result benchmarks/results/nvidia-h200-fp32-dots-diag.json).

    KNARPE_AUTOTUNE=0 python benchmarks/fp32_dots_diag.py [map|tl|anchor|all]   # GPU
    TRITON_INTERPRET=1 python benchmarks/fp32_dots_diag.py map                   # CPU, tiny shapes

One JSON line per (case, variant, given / fused selection): rel err, the number of query rows
off by more than 1e-3 of the largest output, the first of them. Writes $OUT/diag.json if $OUT
is set. The heads kernel is off (HEADS_KERNEL = False) so that G = 1 cases run the tensor-core
kernel too.
"""
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch  # noqa: E402
from benchmarks import cases as C  # noqa: E402
from knarpe_kernels.triton import attention_fwd as F  # noqa: E402
from knarpe_kernels.triton.knn import knn_select_triton  # noqa: E402

dev = "cuda" if torch.cuda.is_available() else "cpu"
tiny = dev == "cpu"
out = []

def err(a, b):
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm().clamp_min(1e-30)) if torch.isfinite(a).all() else float("nan")

def run(case_name, variants, dtype=torch.float32, grad=False):
    case = C.find_case(case_name)
    if tiny:
        case = C.tiny(case)
    scene = C.make_scene(case, device=dev, seed=1)
    mod = C.make_module(case, device=dev, seed=1, backend="triton")
    ref = C.module_copy(mod, dtype=torch.float64, backend="reference")
    with torch.no_grad():
        knn = knn_select_triton(scene["q_pose"], scene["kv_pose"], case.k, kv_invalid=scene["kv_invalid"])
        exp = ref(scene["q"].double(), scene["kv"].double(), scene["q_pose"], scene["kv_pose"], knn=knn)
    for v in variants:
        F.tensor_core_variants = (lambda v: (lambda D, H, dt: (v,)))(v)  # this variant only
        F.HEADS_KERNEL = False
        F.TENSOR_CORE_TOO_BIG.clear()
        for mode in ("given", "fused"):
            t0 = time.time()
            try:
                with torch.no_grad():
                    if mode == "given":
                        o = mod(scene["q"].to(dtype), scene["kv"].to(dtype), scene["q_pose"], scene["kv_pose"], knn=knn)
                    else:
                        o = mod(scene["q"].to(dtype), scene["kv"].to(dtype), scene["q_pose"], scene["kv_pose"], case.k,
                                kv_invalid=scene["kv_invalid"])
                if dev == "cuda":
                    torch.cuda.synchronize()
                e = err(o, exp)
                # per-row view: which queries are wrong
                bad = ((o.double() - exp).abs().amax(-1) > 1e-3 * exp.abs().amax()).flatten()
                r = dict(case=case_name, variant=list(v), mode=mode, err=e, bad_rows=int(bad.sum()),
                         first_bad=[int(i) for i in bad.nonzero()[:8].flatten()], s=round(time.time() - t0, 1))
            except Exception as exc:
                r = dict(case=case_name, variant=list(v), mode=mode, exc=f"{type(exc).__name__}: {str(exc)[:300]}")
            print(json.dumps(r), flush=True)
            out.append(r)
            if mode == "given" and "exc" in r:
                break

if __name__ == "__main__":
    V = [(False, "tf32x3"), (True, "tf32x3"), (True, "ieee"), (False, "ieee"), (False, "tf32")]
    which = sys.argv[1] if len(sys.argv) > 1 else "all"
    if which in ("all", "map"):
        run("intra-map B=1", V if not tiny else [(False, "ieee"), (True, "ieee")])
    if which in ("all", "tl"):
        run("enhance-TL", V[:3] if not tiny else [(False, "ieee")])
    if which in ("all", "anchor"):
        run("anchor-to-all B=1", V[:3] if not tiny else [(False, "ieee")])
    if os.environ.get("OUT"):
        json.dump(out, open(os.path.join(os.environ["OUT"], "diag.json"), "w"), indent=1)
