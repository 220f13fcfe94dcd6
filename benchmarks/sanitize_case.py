"""Small calls of every kernel path, for compute-sanitizer (gpu_check's ``sanitize`` phase).

    compute-sanitizer --tool memcheck  python -m benchmarks.sanitize_case
    compute-sanitizer --tool racecheck python -m benchmarks.sanitize_case --backward-only

Selection (k > N, kv_invalid, dist_limit), forward of both attention kernels (G = 1 heads,
G = 6 tensor cores) in fp32 and bf16, backward with the atomic and the deterministic scatter; the
G = 6 forward and backward also in the compact-heads layout (``COMPACT_HEADS``); v33's absorbed
path (few queries reading the raw key tokens, fp32 under autocast) forward and backward.
Fixed kernel configs (KNARPE_AUTOTUNE=0): autotuning under the sanitizer would take minutes.
Prints one line per call and "sanitize case done" at the end.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("KNARPE_AUTOTUNE", "0")
if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402


def run_layout(module, q, kv, qp, kp, k, kv_invalid, G, layout: str, backward_only: bool) -> None:
    """Forward (fp32, bf16 autocast) unless backward_only, then backward with both scatters."""
    dev = q.device
    for dtype in (None, torch.bfloat16):
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dtype is not None):
            if not backward_only:
                with torch.no_grad():
                    out = module(q, kv, qp, kp, k, kv_invalid=kv_invalid, dist_limit=4.0)
                print(f"forward {layout}G={G} k={k} {dtype}: finite {bool(torch.isfinite(out).all())}", flush=True)
            for deterministic in (False, True):
                qg = q.clone().requires_grad_()
                torch.use_deterministic_algorithms(deterministic, warn_only=True)  # picks the scatter
                try:
                    out = module(qg, kv, qp, kp, k, kv_invalid=kv_invalid)
                    out.float().square().sum().backward()
                finally:
                    torch.use_deterministic_algorithms(False)
                print(f"backward {layout}G={G} k={k} {dtype} deterministic={deterministic}: "
                      f"finite {bool(torch.isfinite(qg.grad).all())}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backward-only", action="store_true", help="only the backward calls (racecheck)")
    p.add_argument("--device", default="cuda")
    p.add_argument("--tiny", action="store_true", help="smaller shapes (the CPU interpreter in CI)")
    args = p.parse_args(argv)
    import knarpe_kernels as kk
    from benchmarks.bench_ab import kernel_knobs

    dev = torch.device(args.device)
    g = torch.Generator(device="cpu").manual_seed(0)
    B, M, N, D, H = (1, 9, 20, 32, 2) if args.tiny else (2, 37, 53, 64, 4)
    ks = ((None, 7), (6, 25)) if args.tiny else ((None, 19), (6, 70))  # the G = 6 k > N: padded slots

    def poses(n):
        return (torch.randn(B, n, 3, generator=g) * 5.0).to(dev)

    qp, kp = poses(M), poses(N)
    kv = torch.randn(B, N, D, generator=g).to(dev)
    kv_invalid = (torch.rand(B, N, generator=g) < 0.2).to(dev)
    module = kk.KnarpeAttention(D, H, backend="triton").to(dev)
    for G, k in ks:
        q = torch.randn(*((B, M, D) if G is None else (B, M, G, D)), generator=g).to(dev)
        # the tensor-core kernels (G = 6) also in their compact-heads layout (an option, own atomics)
        for compact in (False,) if G is None else (False, True):
            with kernel_knobs({"COMPACT_HEADS": compact}):
                run_layout(module, q, kv, qp, kp, k, kv_invalid, G, "compact " if compact else "", args.backward_only)
    # v33's absorbed path: 3 queries over N keys (2 M H <= N), forward and backward
    q_few = torch.randn(B, 3, D, generator=g).to(dev)
    with kernel_knobs({"ABSORBED_KEYS": True}):
        run_layout(module, q_few, kv, qp[:, :3], kp, ks[0][1], kv_invalid, None, "absorbed ", args.backward_only)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    print("sanitize case done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
