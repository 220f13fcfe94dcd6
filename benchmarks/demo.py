"""KNARPE demo: one synthetic HPTR scene through every backend, side by side.

    python -m benchmarks.demo                # what scripts/demo.sh runs
    python benchmarks/demo.py --quick
    TRITON_INTERPRET=1 python -m benchmarks.demo --device cpu   # Triton kernels via the interpreter

The scene is HPTR-like: map polylines on a road grid around the origin (lanes both ways, a ring
road), traffic-light stop points before the junctions, and agents on the lanes, each token with a
global pose (x, y, yaw) and a random feature vector; a few tokens are padding. Two of the paper's
KNARPE blocks run on it (contract section 6):

    intra-map      map tokens attend to their k nearest map tokens        (paper: 1024, k=36)
    anchor-to-all  agents x 6 anchors attend to all tokens, G=6 queries   (paper: 64 x 6 over
                   sharing each agent's pose and neighbour list            1128 tokens, k=360)

Sizes: ``paper`` (the default on CUDA), ``small`` (the default on CPU: 128 map tokens k=16, and
8 agents x 6 over 160 tokens k=36) and ``tiny`` (what the Triton interpreter runs on CPU).
Every backend is compared with a float64 reference fed the same inputs (poses stay float32, as
the contract prescribes); a backend that cannot run says why, in dispatch's words.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib.metadata
import importlib.util
import math
import os
import platform
import statistics
import sys
import time
from typing import Callable, List, Optional, Tuple

import torch

import knarpe_kernels
from knarpe_kernels import KnarpeAttention, knn_select
from knarpe_kernels.dispatch import BACKENDS

D_MODEL, N_HEAD = 256, 4  # the paper's hidden size and heads (d_head = 64, d_rpe = D)
ANCHORS = 6

SIZES = {  # n_map, n_tl, n_agent, k intra-map, k anchor-to-all, batch
    "paper": dict(n_map=1024, n_tl=40, n_agent=64, k_map=36, k_all=360, batch=4),
    "small": dict(n_map=128, n_tl=24, n_agent=8, k_map=16, k_all=36, batch=2),
    "tiny": dict(n_map=32, n_tl=4, n_agent=4, k_map=8, k_all=16, batch=1),
}
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
TOLERANCE = {torch.float32: 1e-4, torch.bfloat16: 5e-2, torch.float16: 1e-2}  # rel err vs float64


# ----------------------------------------------------------------------------- the scene


@dataclasses.dataclass
class Scene:
    map_pose: torch.Tensor  # [B, n_map, 3]
    map_invalid: torch.Tensor  # [B, n_map] bool
    tl_pose: torch.Tensor
    tl_invalid: torch.Tensor
    agent_pose: torch.Tensor
    agent_invalid: torch.Tensor


def _lanes(half: float):
    """Lane centre lines of a 3 x 3 road grid and a ring road: (kind, params, length)."""
    lanes = []
    offsets = (1.75, 5.25)  # two lanes each way, 3.5 m wide
    for c in (-0.5 * half, 0.0, 0.5 * half):
        for o in offsets:
            for sign in (1.0, -1.0):  # driving direction; lanes keep to the right
                lanes.append(("x", (c - sign * o, sign), 2 * half))  # along x at y = c - sign*o
                lanes.append(("y", (c + sign * o, sign), 2 * half))  # along y at x = c + sign*o
    for o in offsets:
        for sign in (1.0, -1.0):
            r = 0.85 * half + sign * o
            lanes.append(("ring", (r, sign), 2 * math.pi * r))
    return lanes


def _on_lane(lane, s: torch.Tensor, half: float) -> torch.Tensor:
    kind, (a, sign), _ = lane
    if kind == "x":
        x = sign * (s - half)
        return torch.stack([x, torch.full_like(s, a), torch.full_like(s, 0.0 if sign > 0 else math.pi)], -1)
    if kind == "y":
        y = sign * (s - half)
        return torch.stack([torch.full_like(s, a), y, torch.full_like(s, math.pi / 2 * sign)], -1)
    phi = sign * s / a
    return torch.stack([a * phi.cos(), a * phi.sin(), phi + sign * math.pi / 2], -1)


def _sample_on_lanes(n: int, half: float, gen: torch.Generator, radius: Optional[float] = None) -> torch.Tensor:
    """n poses at random arc lengths along the lanes (uniform in length), jittered: no ties."""
    lanes = _lanes(half)
    lengths = torch.tensor([ln[2] for ln in lanes], dtype=torch.float64)
    out = []
    while sum(len(o) for o in out) < n:
        lane_id = torch.multinomial(lengths, 4 * n, replacement=True, generator=gen)
        s = torch.rand(4 * n, generator=gen, dtype=torch.float64) * lengths[lane_id]
        poses = torch.empty(4 * n, 3, dtype=torch.float64)
        for i, lane in enumerate(lanes):
            sel = lane_id == i
            if sel.any():
                poses[sel] = _on_lane(lane, s[sel], half)
        if radius is not None:
            poses = poses[poses[:, :2].norm(dim=-1) < radius]
        out.append(poses)
    poses = torch.cat(out)[:n]
    poses[:, :2] += 0.3 * torch.randn(n, 2, generator=gen, dtype=torch.float64)
    poses[:, 2] += 0.05 * torch.randn(n, generator=gen, dtype=torch.float64)
    return poses


def _stop_points(n: int, half: float, gen: torch.Generator) -> torch.Tensor:
    """Traffic-light stop points 8 m before the junctions of the grid, on the incoming lanes."""
    cands = []
    cs = (-0.5 * half, 0.0, 0.5 * half)
    for cx in cs:
        for cy in cs:
            for o in (1.75, 5.25):
                for sign in (1.0, -1.0):
                    cands.append((cx - sign * 8.0, cy - sign * o, 0.0 if sign > 0 else math.pi))
                    cands.append((cx + sign * o, cy - sign * 8.0, math.pi / 2 * sign))
    cands = torch.tensor(cands, dtype=torch.float64)
    pick = torch.randperm(len(cands), generator=gen)[:n]
    poses = cands[pick] if n <= len(cands) else torch.cat([cands, _sample_on_lanes(n - len(cands), half, gen)])
    poses[:, :2] += 0.1 * torch.randn(n, 2, generator=gen, dtype=torch.float64)
    return poses


def make_scene(n_map: int, n_tl: int, n_agent: int, batch: int, seed: int = 0) -> Scene:
    gen = torch.Generator().manual_seed(seed)
    half = 150.0 * min(1.0, max(0.3, math.sqrt(n_map / 1024)))  # keep the density of the paper size
    maps, tls, agents, mi, ti, ai = [], [], [], [], [], []
    for _ in range(batch):
        maps.append(_sample_on_lanes(n_map, half, gen))
        tls.append(_stop_points(n_tl, half, gen))
        agents.append(_sample_on_lanes(n_agent, half, gen, radius=0.7 * half))
        # padding, as in a batched dataset: ~5% of map tokens, ~10% of lights and agents
        for lst, n, frac in ((mi, n_map, 0.05), (ti, n_tl, 0.1), (ai, n_agent, 0.1)):
            pad = torch.zeros(n, dtype=torch.bool)
            pad[n - int(frac * n):] = True
            lst.append(pad)
    sc = Scene(*(torch.stack(x) for x in (maps, mi, tls, ti, agents, ai)))
    for pose, pad in ((sc.map_pose, sc.map_invalid), (sc.tl_pose, sc.tl_invalid), (sc.agent_pose, sc.agent_invalid)):
        pose[pad] = 0.0  # datasets pad poses with zeros
    for f in ("map_pose", "tl_pose", "agent_pose"):
        setattr(sc, f, getattr(sc, f).float())  # poses are float32 in HPTR (and for every backend)
    return sc


@dataclasses.dataclass
class Case:
    name: str
    q: torch.Tensor  # [B, M, D] or [B, M, G, D]
    kv: torch.Tensor
    q_pose: torch.Tensor
    kv_pose: torch.Tensor
    k: int
    kv_invalid: torch.Tensor
    q_invalid: torch.Tensor

    def to(self, device, dtype) -> "Case":
        return Case(self.name, self.q.to(device, dtype), self.kv.to(device, dtype), self.q_pose.to(device),
                    self.kv_pose.to(device), self.k, self.kv_invalid.to(device), self.q_invalid.to(device))

    def shape(self) -> str:
        B, M = self.q.shape[:2]
        g = f"x{self.q.shape[2]}" if self.q.dim() == 4 else ""
        return f"B={B} M={M}{g} N={self.kv.shape[1]} k={self.k}"


def make_cases(size: str, seed: int = 0, batch: Optional[int] = None) -> List[Case]:
    cfg = dict(SIZES[size])
    B = batch or cfg["batch"]
    sc = make_scene(cfg["n_map"], cfg["n_tl"], cfg["n_agent"], B, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    feat = lambda *shape: torch.randn(*shape, generator=gen)  # noqa: E731  (layer-normed features)
    map_feat = feat(B, cfg["n_map"], D_MODEL)
    all_feat = torch.cat([map_feat, feat(B, cfg["n_tl"], D_MODEL), feat(B, cfg["n_agent"], D_MODEL)], 1)
    all_pose = torch.cat([sc.map_pose, sc.tl_pose, sc.agent_pose], 1)
    all_invalid = torch.cat([sc.map_invalid, sc.tl_invalid, sc.agent_invalid], 1)
    anchors = feat(B, cfg["n_agent"], ANCHORS, D_MODEL)
    return [
        Case("intra-map", map_feat, map_feat, sc.map_pose, sc.map_pose, cfg["k_map"], sc.map_invalid, sc.map_invalid),
        Case("anchor-to-all", anchors, all_feat, sc.agent_pose, all_pose, cfg["k_all"], all_invalid,
             sc.agent_invalid),
    ]


# ----------------------------------------------------------------------------- running


@dataclasses.dataclass
class Row:
    case: str
    shape: str
    backend: str
    rel_err: Optional[float] = None
    ms: Optional[float] = None
    peak_mib: Optional[float] = None
    note: str = ""
    failed: bool = False


def _why_not(case: Case, module: KnarpeAttention, backend: str) -> Optional[str]:
    """Dispatch's reason why ``backend`` cannot run this call (None: it can)."""
    try:
        knarpe_kernels.explain_backend(case.q, module, k=case.k, backend=backend, needs_grad=False)
    except RuntimeError as exc:
        msg = str(exc)
        return msg.split(": ", 1)[1] if ": " in msg else msg
    return None


def _module_missing(name: str) -> Optional[str]:
    try:
        found = importlib.util.find_spec(name) is not None
    except ImportError:
        found = False
    return None if found else f"{name} is not written yet"


def _forward(case: Case, module: KnarpeAttention, backend: str) -> Callable[[], torch.Tensor]:
    if backend == "reference":
        # The reference pipeline, spelled out: reference KNN, then the gather attention on that
        # selection. (Plain backend='reference' takes the Triton KNN kernel on CUDA.)
        def run():
            knn = knn_select(case.q_pose, case.kv_pose, case.k, kv_invalid=case.kv_invalid, backend="reference")
            return module(case.q, case.kv, case.q_pose, case.kv_pose, knn=knn, q_invalid=case.q_invalid)
    else:
        def run():
            return module(case.q, case.kv, case.q_pose, case.kv_pose, case.k, kv_invalid=case.kv_invalid,
                          q_invalid=case.q_invalid)
    return run


def _time_ms(fn: Callable[[], torch.Tensor], device: torch.device, quick: bool) -> float:
    if device.type == "cuda":
        if importlib.util.find_spec("triton") is not None:
            from triton.testing import do_bench

            return float(do_bench(fn, warmup=10 if quick else 25, rep=30 if quick else 100, return_mode="median"))
        fn()
        times = []
        for _ in range(5 if quick else 20):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end))
        return statistics.median(times)
    fn()  # warm-up
    times: List[float] = []
    budget, t_end = (0.2 if quick else 1.0), time.perf_counter()
    while len(times) < 3 or (len(times) < 50 and time.perf_counter() - t_end < budget):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _peak_mib(fn: Callable[[], torch.Tensor], device: torch.device) -> Optional[float]:
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    out = fn()
    torch.cuda.synchronize(device)
    peak = torch.cuda.max_memory_allocated(device) - base
    del out
    return peak / 2**20


def _rel_err(out: torch.Tensor, ref: torch.Tensor) -> float:
    diff = (out.double() - ref).norm()
    return float(diff / ref.norm().clamp_min(1e-300))


def run_case(case: Case, dtype: torch.dtype, device: torch.device, backends, quick: bool, interp_ok: bool,
             seed: int) -> Tuple[List[Row], str]:
    torch.manual_seed(seed)
    module = KnarpeAttention(D_MODEL, N_HEAD).to(device, dtype).eval()
    c = case.to(device, dtype)
    with torch.no_grad():
        # float64 oracle: the same (rounded) weights and inputs, reference path in float64
        oracle = copy.deepcopy(module).double()
        oracle.backend = "reference"
        c64 = Case(c.name, c.q.double(), c.kv.double(), c.q_pose.double(), c.kv_pose.double(), c.k,
                   c.kv_invalid, c.q_invalid)
        ref = _forward(c64, oracle, "reference")()
        del oracle
        module.backend = "auto"
        auto = knarpe_kernels.explain_backend(c.q, module, k=c.k, needs_grad=False).chosen
        rows = []
        for name in backends:
            row = Row(case.name, c.shape(), name)
            rows.append(row)
            module.backend = name
            why = _why_not(c, module, name) if name != "reference" else None
            if why is None and name == "triton":
                why = _module_missing("knarpe_kernels.triton.attention_fwd")
                if why is None and device.type == "cpu" and not interp_ok:
                    why = "the interpreter is too slow for this size: it runs the tiny cases (--size tiny)"
            if why is not None:
                row.note = f"cannot run: {why}"
                continue
            fn = _forward(c, module, name)
            try:
                out = fn()
                row.rel_err = _rel_err(out, ref)
                if c.q_invalid.any() and bool(out[c.q_invalid].ne(0).any()):
                    row.note, row.failed = "padding queries are not exactly 0", True
                del out
                row.ms = _time_ms(fn, device, quick)
                row.peak_mib = _peak_mib(fn, device)
            except Exception as exc:  # a backend under construction must not hide the others
                missing = isinstance(exc, ModuleNotFoundError) and (exc.name or "").startswith("knarpe_kernels")
                row.note = f"{'cannot run' if missing else 'ERROR'}: {type(exc).__name__}: {exc}".splitlines()[0]
                row.failed = not missing
                continue
            if row.rel_err is not None and not row.rel_err <= TOLERANCE[dtype]:
                row.note, row.failed = f"rel err above {TOLERANCE[dtype]:g}", True
            if name == "triton" and device.type == "cpu":
                row.note = (row.note + "; " if row.note else "") + "Triton interpreter: time is not a GPU time"
    return rows, auto


# ----------------------------------------------------------------------------- report


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({cpu_model()}, {torch.get_num_threads()} threads)"


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _fmt(x: Optional[float], spec: str) -> str:
    return "-" if x is None else format(x, spec)


def print_table(rows: List[Row]) -> None:
    head = ("case", "shape", "backend", "rel err", "time ms", "peak MiB", "note")
    cells = [head] + [(r.case, r.shape, r.backend, _fmt(r.rel_err, ".1e"), _fmt(r.ms, ".3f"),
                       _fmt(r.peak_mib, ".1f") if r.ms is not None and r.peak_mib is not None
                       else ("n/a" if r.ms is not None else "-"), r.note) for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(head) - 1)]
    for i, row in enumerate(cells):
        print("  ".join(v.ljust(w) if j < 3 else v.rjust(w) for j, (v, w) in enumerate(zip(row, widths)))
              + "  " + row[-1])
        if i == 0:
            print("  ".join("-" * w for w in widths) + "  " + "-" * 4)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.demo", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="auto", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    p.add_argument("--dtype", default="float32", choices=sorted(DTYPES))
    p.add_argument("--size", choices=sorted(SIZES), help="scene size (default: paper on CUDA, small on CPU)")
    p.add_argument("--batch", type=int, help="scenes per batch (default: the size's)")
    p.add_argument("--backends", default=",".join(("reference",) + tuple(b for b in BACKENDS if b != "reference")),
                   help="comma-separated list (default: all)")
    p.add_argument("--quick", action="store_true", help="fewer timing repeats")
    p.add_argument("--threads", type=int, help="CPU threads for torch (default: torch's own choice; on a busy "
                   "machine --threads 1 gives steadier CPU times)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            p.error("--device cuda: torch sees no CUDA GPU here")
    dtype = DTYPES[args.dtype]
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    for b in backends:
        if b not in BACKENDS:
            p.error(f"unknown backend {b!r} (choose from {', '.join(BACKENDS)})")
    interp = os.environ.get("TRITON_INTERPRET") == "1"
    sizes = [args.size] if args.size else (["paper"] if device.type == "cuda" else ["small"])
    if device.type == "cpu" and interp and "triton" in backends and "tiny" not in sizes:
        sizes.append("tiny")  # the interpreter runs the Triton kernels on a tiny scene only

    print(f"KNARPE demo | device: {_device_name(device)} | torch {torch.__version__} | triton "
          f"{_version('triton')} | TRITON_INTERPRET={os.environ.get('TRITON_INTERPRET', 'unset')}")
    print(f"D={D_MODEL}, {N_HEAD} heads (d_head={D_MODEL // N_HEAD}, d_rpe={D_MODEL}), {args.dtype}, forward "
          f"without grad; rel err = |out - ref64| / |ref64| (Frobenius) against a float64 reference; time = median "
          f"of {'do_bench' if device.type == 'cuda' else 'time.perf_counter'} runs")
    t_start = time.perf_counter()
    rows, notes = [], []
    for size in sizes:
        for case in make_cases(size, args.seed, args.batch):
            case.name = f"{case.name} [{size}]"
            interp_ok = size == "tiny"
            case_rows, auto = run_case(case, dtype, device, backends, args.quick, interp_ok, args.seed)
            rows += case_rows
            B, M, K = case.q.shape[0], case.q.shape[1], case.k
            per_pair = 2 * B * M * K * 2 * D_MODEL * torch.finfo(dtype).bits // 8 / 2**20
            notes.append(f"{case.name}: backend='auto' picks {auto!r}; the reference materialises two "
                         f"[B, M, k, 2D] per-pair tensors = {per_pair:.1f} MiB, which the fused kernel avoids")
    print()
    print_table(rows)
    print()
    for n in notes:
        print(n)
    if device.type == "cpu" and not interp and "triton" in backends:
        print("Triton on CPU: TRITON_INTERPRET=1 python -m benchmarks.demo  (adds a tiny scene run by the interpreter)")
    if device.type == "cpu":
        print("CPU times are wall-clock medians and swing with other load on the machine (try --threads 1).")
    failed = [r for r in rows if r.failed]
    print(f"done in {time.perf_counter() - t_start:.1f} s; "
          + (f"{len(failed)} backend run(s) FAILED" if failed else "every backend that ran matches the float64 reference"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
