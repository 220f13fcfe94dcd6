"""Where the G = 1 heads kernels' time goes, per HPTR layer shape (the training step's 14
heads-kernel calls: 1.6 ms of backward, 0.66 ms of forward on the H100, session 34/36).

    python benchmarks/heads_probe.py [--dtypes bf16,fp32] [--budget-s S] [--out DIR]    # GPU
    TRITON_INTERPRET=1 python benchmarks/heads_probe.py --tiny                           # CPU, runs once

For each layer shape of the model's training step (B = 1, D = 256, H = 4, d_rpe = 256; attention
dropout 0.1 as in training unless ``--dropout`` says otherwise):

* ``fwd``: the forward core (``attention_core_forward`` with a given selection), whole
  lists and the split plan that graph mode uses, and the forward heads kernel alone per config;
* ``bwd``: the backward core as the model runs it (atomics into dkv) and the deterministic one
  (coefficients, then the key-centric kernel over the transposed lists);
* the backward core with the neighbour lists split over several programs
  (``attention_bwd.BACKWARD_SPLITS``: whole lists, the heuristic, forced counts);
* the backward heads kernel alone for each launch config (BLOCK_K, warps), with atomics and
  with the coefficient stores instead (the same kernel without the atomics: what they cost).

Each time is the median of ``triton.testing.do_bench_cudagraph`` (one CUDA graph of the call,
so no host time), in microseconds. Every record goes to DIR/heads_probe.json; a table last.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch  # noqa: E402
import triton  # noqa: E402
import triton.language as tl  # noqa: E402

from knarpe_kernels.triton import attention_bwd as B  # noqa: E402
from knarpe_kernels.triton import attention_fwd as F  # noqa: E402
from knarpe_kernels import dispatch  # noqa: E402

# (name, queries, keys, k, calls per training step): the heads-kernel layers of HPTR's training step
SHAPES = [
    ("intra-map", 1024, 1024, 36, 6),
    ("TL-self", 40, 40, 36, 2),
    ("TL-to-map", 40, 1024, 72, 2),
    ("agent-self", 64, 64, 36, 2),
    ("agent-to-all", 64, 1064, 144, 2),
]
TINY_SHAPES = [("tiny-map", 37, 41, 9, 1), ("tiny-cross", 5, 50, 21, 1)]
CONFIGS = [(2, 1), (2, 2), (4, 2), (4, 4), (8, 4), (8, 8), (16, 4), (16, 8), (32, 8)]
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}


def scene_poses(N, g):
    """[1, N, 3] key poses spread over a square whose side grows with sqrt(N) (1024 keys: 100 m)."""
    side = 100.0 * math.sqrt(max(N, 1) / 1024)
    return torch.cat([(torch.rand(1, N, 2, generator=g) - 0.5) * side,
                      (torch.rand(1, N, 1, generator=g) - 0.5) * 2 * math.pi], -1)


def core_inputs(q_pose, kv_pose, k, G, dtype, device, D, H, d_rpe, g):
    """The core's inputs for these poses (random features from ``g``) with a real selection: each
    query's k nearest keys (fewer keys than k: the rest masked)."""
    M, N = q_pose.shape[1], kv_pose.shape[1]
    q_scaled = torch.randn(1, M, G, D, generator=g) / math.sqrt(D // H)
    qhat = torch.randn(1, M, G, H, d_rpe, generator=g) / math.sqrt(d_rpe)
    kv_proj = torch.randn(1, N, 2 * D, generator=g)
    d2 = ((q_pose[:, :, None, :2] - kv_pose[:, None, :, :2]) ** 2).sum(-1)
    kk = min(k, N)
    idx = d2.topk(kk, dim=-1, largest=False).indices
    if kk < k:
        idx = torch.cat([idx, torch.zeros(1, M, k - kk, dtype=idx.dtype)], -1)
    masked = torch.zeros(1, M, k, dtype=torch.bool)
    masked[..., kk:] = True
    to = dict(device=device)
    return dict(q_scaled=q_scaled.to(dtype).to(**to), qhat=qhat.to(dtype).to(**to), kv_proj=kv_proj.to(dtype).to(**to),
                q_pose=q_pose.to(**to), kv_pose=kv_pose.to(**to), idx=idx.to(**to), masked=masked.to(**to))


def make_inputs(M, N, k, dtype, device, D, H, d_rpe, seed=0):
    """A G = 1 layer's core inputs: queries next to the first M keys, a real selection."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    kv_pose = scene_poses(N, g)
    q_pose = kv_pose[:, :M].clone() if M <= N else torch.cat([kv_pose, kv_pose[:, : M - N]], 1)
    q_pose = q_pose + 0.01 * torch.randn(q_pose.shape, generator=g)
    return core_inputs(q_pose, kv_pose, k, 1, dtype, device, D, H, d_rpe, g)


def timer(device, rep_ms):
    if device.type != "cuda":
        def once(fn):
            t = time.perf_counter()
            fn()
            return (time.perf_counter() - t) * 1e6
        return once

    def graphed(fn):
        # no graph_mode() here: it switches on the forward's split plan, so a "whole lists" call
        # would split in the capture (sessions 36-37's "fwd core (whole)" rows of the small layers
        # were split plans); a call that wants the graphs' plan enters graph_mode() itself
        fn()  # compile / autotune outside the capture
        torch.cuda.synchronize()
        return triton.testing.do_bench_cudagraph(fn, rep=rep_ms) * 1e3
    return graphed


def heads_bwd_launch(inp, fwd, dz, dsigma, config, deterministic, dropout_p=0.0):
    """The backward heads kernel alone (the launcher's arguments), one config."""
    q, qhat, kv = inp["q_scaled"], inp["qhat"], inp["kv_proj"]
    _, M, G, D = q.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    N, K = kv.shape[1], inp["idx"].shape[2]
    z, sigma, lse, kept = fwd
    device = q.device
    dkv = torch.zeros((1, N, 2 * D), dtype=torch.float32, device=device)
    coef = torch.empty((1, M, K, 2 * H), dtype=torch.float32, device=device) if deterministic else dkv
    dq = torch.empty((1, M, 1, D), dtype=q.dtype, device=device)
    dqhat = torch.empty((1, M, 1, H, d_rpe), dtype=q.dtype, device=device)
    f_xy = F.frequency_table(d_rpe, torch.float32, device)
    zeros_h = torch.zeros_like(lse)
    args = (q, qhat, kv, inp["q_pose"], inp["kv_pose"], inp["idx"], inp["masked"].view(torch.int8), f_xy, f_xy,
            lse, z, sigma, kept, dz, dsigma, zeros_h, zeros_h, dq, dqhat, dkv, coef, M, N, K, dropout_p,
            torch.zeros(1, dtype=torch.int64, device=device))
    bk, w = config
    kw = dict(split_len=K, H=H, DH=D // H, D_RPE=d_rpe, U_PAD=F.rpe_pad(d_rpe, dots=False),
              GH_PAD=F.rows_pad(1, H, q.dtype), HAS_INVALID=False, DROPOUT=dropout_p > 0.0, DETERMINISTIC=deterministic,
              SPLIT=False, ACC=tl.float32, MANY_PROGRAMS=F.many_programs(M, device), BLOCK_K=bk, num_warps=w)
    if "SIGMA_DELTA" in B._bwd_heads_jit.arg_names:  # v24 on (an older tree's copy has no such flag)
        kw["SIGMA_DELTA"] = True

    def run():
        B._bwd_heads_jit[(M, 1, 1)](*args, **kw)
    return run


def heads_fwd_launch(inp, config, dropout_p, seed):
    """The forward heads kernel alone on whole lists (the launcher's arguments), one config."""
    q, qhat, kv = inp["q_scaled"], inp["qhat"], inp["kv_proj"]
    _, M, G, D = q.shape
    H, d_rpe = qhat.shape[3], qhat.shape[4]
    N, K = kv.shape[1], inp["idx"].shape[2]
    device = q.device
    z = torch.empty((1, M, 1, D), dtype=torch.float32, device=device)
    sigma = torch.empty((1, M, 1, H, d_rpe), dtype=torch.float32, device=device)
    lse = torch.empty((1, M, 1, H), dtype=torch.float32, device=device)
    kept = torch.empty_like(lse)
    f_xy = F.frequency_table(d_rpe, torch.float32, device)
    bk, w = config

    def run():
        F._knarpe_fwd_heads_jit[(M, 1, 1)](
            q, qhat, kv, inp["q_pose"], inp["kv_pose"], inp["idx"], inp["masked"].view(torch.int8), f_xy,
            z, sigma, lse, kept, M, N, K, dropout_p, seed, K, D, H * d_rpe,
            KV_ROW=2 * D, H=H, DH=D // H, D_RPE=d_rpe, U_PAD=F.rpe_pad(d_rpe, dots=False),
            GH_PAD=F.rows_pad(1, H, q.dtype), DROPOUT=dropout_p > 0.0, ACC=tl.float32,
            MANY_PROGRAMS=F.many_programs(M, device), BLOCK_K=bk, num_warps=w)
    return run


def probe_shape(name, M, N, k, calls, dtype, device, t, D, H, d_rpe, configs, split_list, records, deadline,
                dropout_p=0.0):
    inp = make_inputs(M, N, k, dtype, device, D, H, d_rpe)
    knn = (inp["idx"], inp["masked"])
    seed = torch.zeros(1, dtype=torch.int64, device=device)  # a tensor: a Python int is copied in, not capturable
    core = dict(q_scaled=inp["q_scaled"], qhat=inp["qhat"], kv_proj=inp["kv_proj"], q_pose=inp["q_pose"],
                kv_pose=inp["kv_pose"], seed=seed)
    core["dropout_p"] = dropout_p
    z, sigma, lse, kept, idx, masked = F.attention_core_forward(**core, k=k, knn=knn)
    g = torch.Generator(device="cpu").manual_seed(1)
    dz = torch.randn(z.shape, generator=g).to(device)
    dsigma = torch.randn(sigma.shape, generator=g).to(device) * 0.1
    base = dict(layer=name, M=M, N=N, k=k, calls=calls, dtype=str(dtype).replace("torch.", ""), dropout_p=dropout_p)

    def rec(kind, us, **extra):
        records.append(dict(base, kind=kind, us=us, **extra))
        print(f"  {name:13s} {base['dtype']:8s} {kind:34s} {us:9.1f} us  {extra if extra else ''}", flush=True)

    for plan in ("whole", "graph-split"):
        def fwd_call(plan=plan):
            if plan == "whole":
                return F.attention_core_forward(**core, k=k, knn=knn)
            with dispatch.graph_mode():
                return F.attention_core_forward(**core, k=k, knn=knn)
        splits = 1
        if plan != "whole":
            with dispatch.graph_mode():  # the plan graph_mode() gives (outside it: 1)
                splits = F.split_count(1, M, k, device)[0]
        rec(f"fwd core ({plan})", t(fwd_call), splits=splits)
    def bwd_call(det=False):
        return B.attention_core_backward(inp["q_scaled"], inp["qhat"], inp["kv_proj"], inp["q_pose"],
                                         inp["kv_pose"], idx, masked, lse, z, sigma, kept, dz, dsigma, None,
                                         None, dropout_p=dropout_p, seed=seed, deterministic=det)
    rec("bwd core (deterministic)", t(lambda: bwd_call(True)))
    saved = B.BACKWARD_SPLITS
    try:
        for count in [1, None] + split_list:  # whole lists, the heuristic, forced counts
            B.BACKWARD_SPLITS = count
            splits = B.heads_backward_splits(1, M, k, device)[0]
            label = "whole" if count == 1 else ("heuristic" if count is None else f"x{count}")
            rec(f"bwd core (atomics, {label})", t(bwd_call), splits=splits)
    finally:
        B.BACKWARD_SPLITS = saved
    for config in configs:
        if time.time() > deadline:
            return
        rec(f"fwd kernel BK={config[0]} w={config[1]}", t(heads_fwd_launch(inp, config, dropout_p, seed)),
            BLOCK_K=config[0], warps=config[1])
    for config in configs:
        for det in (False, True):
            if time.time() > deadline:
                return
            fn = heads_bwd_launch(inp, (z, sigma, lse, kept), dz, dsigma, config, det, dropout_p)
            rec(f"bwd kernel {'coef' if det else 'atomic'} BK={config[0]} w={config[1]}", t(fn),
                BLOCK_K=config[0], warps=config[1], atomics=not det)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dtypes", default="bf16")
    p.add_argument("--layers", default="", help="comma list of layer names (default: all)")
    p.add_argument("--splits", default="2,4", help="backward split counts to time beside whole lists")
    p.add_argument("--dropout", type=float, default=0.1, help="attention dropout (HPTR trains with 0.1)")
    p.add_argument("--configs", default="", help="launch configs BLOCK_K:warps, comma list (default: a sweep)")
    p.add_argument("--budget-s", type=float, default=240.0)
    p.add_argument("--rep-ms", type=float, default=30.0)
    p.add_argument("--tiny", action="store_true", help="CPU interpreter shapes (D 32, H 2, d_rpe 32)")
    p.add_argument("--out", default=os.environ.get("OUT", "."))
    p.add_argument("--once", default="", metavar="LAYER",
                   help="run that layer's forward and backward core once, eagerly, and stop (for ncu)")
    a = p.parse_args(argv)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    tiny = a.tiny or device.type != "cuda"
    D, H, d_rpe = (32, 2, 32) if tiny else (256, 4, 256)
    shapes = TINY_SHAPES if tiny else SHAPES
    if a.layers:
        shapes = [s for s in shapes if s[0] in a.layers.split(",")]
    configs = CONFIGS[3:5] if tiny else CONFIGS
    if a.configs:
        configs = [tuple(int(v) for v in c.split(":")) for c in a.configs.split(",")]
    split_list = [int(s) for s in a.splits.split(",") if s]
    if a.once:
        name, M, N, k, _ = next(s for s in shapes if s[0] == a.once)
        dtype = DTYPES[a.dtypes.split(",")[0]]
        inp = make_inputs(M, N, k, dtype, device, D, H, d_rpe)
        z, sigma, lse, kept, idx, masked = F.attention_core_forward(
            inp["q_scaled"], inp["qhat"], inp["kv_proj"], inp["q_pose"], inp["kv_pose"], k=k,
            knn=(inp["idx"], inp["masked"]))
        B.attention_core_backward(inp["q_scaled"], inp["qhat"], inp["kv_proj"], inp["q_pose"], inp["kv_pose"], idx,
                                  masked, lse, z, sigma, kept, torch.randn_like(z), torch.randn_like(sigma), None,
                                  None)
        if device.type == "cuda":
            torch.cuda.synchronize()
        print(f"heads_probe --once {name}: done")
        return
    t = timer(device, a.rep_ms)
    deadline = time.time() + a.budget_s
    records = []
    name = torch.cuda.get_device_name() if device.type == "cuda" else "cpu (interpreter)"
    print(f"heads_probe: {name} | torch {torch.__version__} | triton {triton.__version__}", flush=True)
    for dname in a.dtypes.split(","):
        for shape in shapes:
            if time.time() > deadline:
                break
            probe_shape(*shape, DTYPES[dname], device, t, D, H, d_rpe, configs, split_list, records, deadline,
                        dropout_p=a.dropout)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(device=name, torch=torch.__version__, triton=triton.__version__, D=D, H=H, d_rpe=d_rpe)
    (out / "heads_probe.json").write_text(json.dumps(dict(meta=meta, records=records), indent=1))
    print(f"\ndropout {a.dropout}; kernel times: best config (BLOCK_K, warps)")
    print("layer          dtype    fwd kernel        bwd: atomic (BK,w)  coef (BK,w)        | core: fwd whole / split"
          "   bwd whole / heuristic (splits) / best forced")
    for dname in a.dtypes.split(","):
        for shape in shapes:
            rs = [r for r in records if r["layer"] == shape[0] and r["dtype"] == str(DTYPES[dname]).replace("torch.", "")]
            if not rs:
                continue

            def best(pred):
                c = [r for r in rs if pred(r)]
                return min(c, key=lambda r: r["us"]) if c else None
            bf = best(lambda r: r["kind"].startswith("fwd kernel"))
            ba = best(lambda r: r["kind"].startswith("bwd kernel atomic"))
            bc = best(lambda r: r["kind"].startswith("bwd kernel coef"))
            one = {r["kind"]: r for r in rs}
            forced = best(lambda r: r["kind"].startswith("bwd core (atomics, x"))

            def us(kind):
                r = one.get(kind)
                return f"{r['us']:.1f}" if r else "-"

            def fmt(r):
                return "-" if r is None else f"{r['us']:.1f} ({r['BLOCK_K']},{r['warps']})"
            heur = one.get("bwd core (atomics, heuristic)")
            heur_s = f"({heur['splits']})" if heur else ""
            forced_s = "-" if forced is None else f"{forced['us']:.1f} (x{forced['splits']})"
            print(f"{shape[0]:14s} {dname:8s} {fmt(bf):17s} {fmt(ba):19s} {fmt(bc):18s} | {us('fwd core (whole)')} / "
                  f"{us('fwd core (graph-split)')}   {us('bwd core (atomics, whole)')} / "
                  f"{us('bwd core (atomics, heuristic)')} {heur_s} / {forced_s}")


if __name__ == "__main__":
    main()
