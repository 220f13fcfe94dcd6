"""The whole HPTR model, backend="reference" vs backend="triton", in one run on one card.

    python benchmarks/bench_hptr.py --out $OUT                 # full: 64/128/256/512 agents x 1024/4096 map
    python benchmarks/bench_hptr.py --out $OUT --quick         # 64 and 256 agents, 1024 map polylines
    python benchmarks/bench_hptr.py --device cpu --quick --tiny --out /tmp/hptr-smoke   # CPU smoke test
    python benchmarks/bench_hptr.py --scenes 64x4096,512x1024 --batch 3 --measures train,train_graphed

    from benchmarks.bench_hptr import run; rows = run(out_dir, quick=True)   # from another script

Scenes (B = 1 unless --batch): map polylines of 20 nodes on a road grid (lanes both ways, road edges and
crosswalks, within ~200 m for 1024 polylines, the side growing with sqrt(polylines)), a tail of
4-12 % padding polylines and shorter polylines with padding nodes; 40 traffic lights at lane
starts (10-40 % off); agents on the lanes (vehicles, cyclists) and edges/crosswalks
(pedestrians), 11 history steps (some agents seen for fewer steps), 5-20 % padding agents with
all steps invalid; attributes of the published widths (agents 29, map 38, lights 5) with local
coordinates in the first channels, one-hot types and random values in the rest (never zeros,
except padding). One set of random weights (the WOMD configuration, 15.14 M parameters) for
both backends.

Measures, per scene x dtype x backend (fp32; bf16 = torch.autocast(bfloat16) around the fp32
model, entered inside every timed call):
  offline         model(...) whole, eval mode, no_grad
  stream          session.step(...) (the map encoded once by model.stream), eval, no_grad
  stream_graphed  the same step as a CUDA graph (hptr.graphs.capture_step), inputs copied in
                  every call; for both backends
  stream_compiled_graphed
                  the step compiled by torch.compile (inductor) and then captured
                  (capture_step(compile=True)); first scene only, for both backends (compiling
                  takes tens of seconds per row)
  stream_frozen_graphed
                  the same with inductor's freezing (capture_step(compile={"options":
                  {"freezing": True}})): the weights, and so every weight cast and
                  weight-derived tensor, folded into constants of the compiled step
  offline_compiled_graphed
                  the offline forward compiled by torch.compile (inductor, fullgraph, static
                  shapes) and then captured (hptr.graphs.capture); first scene only
  offline_graphed the offline forward of a fixed-size scene as a CUDA graph (hptr.graphs.capture),
                  inputs copied in every call; for both backends (batches padded to fixed sizes
                  are how a deployed model sees scenes)
  train           train mode: forward, loss = sum of conf and pred (a stand-in until a real
                  training loss exists), backward, AdamW step (lr 1e-6; fused on CUDA), zero_grad
  train_graphed   the same step captured whole (hptr.graphs.capture_train_step, AdamW
                  capturable): replays of forward, loss, backward and optimizer step (CUDA);
                  capture_peak_mib / static_mib: the memory of the warm-up and capture
  train_compiled  the train step with the model compiled by torch.compile (inductor, fullgraph,
                  static shapes; AOTAutograd's backward), AdamW eager; first scene only (CUDA)
  train_compiled_graphed
                  the model compiled so (the capture's warm-up runs compile it), then the whole
                  step captured by capture_train_step: inductor's fused elementwise work and no
                  host; first scene only (CUDA)
  check           (one row per scene x dtype) relative errors of both backends' offline outputs
                  against the reference backend in fp32, and stream == offline
  kernels         (first scene only) CUDA kernels launched by one eager step / forward (profiler)

Timing: median of ``triton.testing.do_bench(fn, warmup=25, rep=R)`` with R = max(100 ms, 3 x
the call's time), so a slow call still gets 3 timed runs (do_bench takes 5 more runs to
estimate); the 20th/80th percentiles and the run count are kept. On CPU: host clock.
Memory: ``max_memory_allocated`` after ``reset_peak_memory_stats``, minus ``memory_allocated``
before the call (model, optimizer state, map session and graph pool are static and excluded;
the graph's static footprint is reported separately as ``static_mib``).

Robustness (CUDA): the measurements run in a child process that writes one event line per item;
this process records every row (ok / error / refused / oom / timeout / crashed / skipped /
unavailable), rewrites ``<gpu>-hptr.json`` after each one, restarts the child past an item that
crashed it or broke its CUDA context, kills an item that runs past ``--item-timeout-s``, and
stops starting items when ``--budget-s`` is spent. A short table is printed last.
"""

from __future__ import annotations

import argparse
import copy
import gc
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_forward import _json_default, kernel_profile, slugify  # noqa: E402  (one naming of results files)

ROOT = Path(__file__).resolve().parents[1]

BACKENDS = ("triton", "reference")
DTYPES = ("bf16", "fp32")
INFER_MEASURES = ("offline", "offline_graphed", "stream", "stream_graphed")
COMPILED_MEASURES = ("stream_frozen_graphed", "stream_compiled_graphed", "offline_compiled_graphed", "train_compiled",
                     "train_compiled_graphed")
TRAIN_MEASURES = ("train", "train_graphed")
MEASURES = ("check",) + INFER_MEASURES + TRAIN_MEASURES + COMPILED_MEASURES + ("kernels",)
SCENES_FULL = [(64, 1024), (128, 1024), (256, 1024), (512, 1024), (64, 4096), (128, 4096), (256, 4096),
               (512, 4096)]
SCENES_QUICK = [(64, 1024), (256, 1024)]
SCENES_TINY_FULL = [(4, 32), (8, 32), (16, 32), (4, 64)]
SCENES_TINY_QUICK = [(4, 32), (8, 32)]
N_TL, N_STEPS, N_NODES = 40, 11, 20
TINY_TL = 4
TINY_MODEL = dict(hidden_dim=32, n_head=2, n_future_steps=8)  # d_head 16, d_rpe 32: Triton-capable
TRAIN_LOSS_NOTE = ("loss = conf.float().sum() + pred.float().sum(): a stand-in until a real training loss "
                   "exists (it exercises the same forward, backward and optimizer step; a real loss adds "
                   "only a few small kernels)")
TARGETS = {
    "stream_ms": 1.0,  # streaming step, 64 agents, bf16, <= 1 ms
    "offline_ms": 3.0,  # offline forward, 64 agents, bf16, <= 3 ms
    "speedup_infer": 10.0,  # both >= 10x the reference backend
    "speedup_train": 3.0,  # training step >= 3x faster
    "memory_train": 1 / 3,  # with <= 1/3 of the memory
}


def _train_loss(out):
    """The stand-in training loss (TRAIN_LOSS_NOTE) of the model's (valid, conf, pred)."""
    _, conf, pred = out
    return conf.float().sum() + pred.float().sum()


EVENTS_NAME = "bench_hptr.events.jsonl"
LOG_NAME = "bench_hptr.log"


def log(msg: str) -> None:
    print(f"[bench_hptr] {msg}", flush=True)


def err_str(exc: BaseException, limit: int = 800) -> str:
    text = f"{type(exc).__name__}: {exc}".strip().replace("\n", " | ")
    return text if len(text) <= limit else text[:limit] + " ..."


def _finite(x):
    """JSON-safe numbers: NaN/inf as strings."""
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def atomic_write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=_json_default)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# the plan: one item per row, in priority order
def scene_name(A: int, M: int) -> str:
    return f"A{A}-M{M}"


def plan(quick: bool, tiny: bool, device: str, backends: Sequence[str] = BACKENDS,
         dtypes: Sequence[str] = DTYPES, measures: Optional[Sequence[str]] = None,
         scenes: Optional[Sequence[Tuple[int, int]]] = None, batch: int = 1) -> List[Dict[str, Any]]:
    """Items in the order they run: each scene (fewest agents and map first), bf16 before fp32,
    inference (check, then offline / stream / stream_graphed per backend) before training; the
    compiled graphed step and the kernel counts (CUDA, first scene) last. ``measures``: only
    those (``MEASURES``); ``scenes``: (agents, map polylines) pairs instead of the quick / full
    lists; ``batch``: scenes per call (the paper trains 3 per GPU)."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if scenes is not None:
        scenes = list(scenes)
    elif tiny:
        scenes = SCENES_TINY_QUICK if quick else SCENES_TINY_FULL
    else:
        scenes = SCENES_QUICK if quick else SCENES_FULL
    items: List[Dict[str, Any]] = []
    for si, (A, M) in enumerate(scenes):
        for dtype in dtypes:
            items.append(dict(scene=scene_name(A, M), agents=A, map=M, dtype=dtype, backend="both", measure="check"))
            for measure in INFER_MEASURES:
                for backend in backends:
                    items.append(dict(scene=scene_name(A, M), agents=A, map=M, dtype=dtype, backend=backend,
                                      measure=measure))
            for measure in TRAIN_MEASURES:
                for backend in backends:
                    items.append(dict(scene=scene_name(A, M), agents=A, map=M, dtype=dtype, backend=backend,
                                      measure=measure))
    if device.startswith("cuda") and scenes:  # last: nice to have
        A, M = scenes[0]
        for measure in COMPILED_MEASURES + ("kernels",):
            for dtype in dtypes:
                for backend in backends:
                    items.append(dict(scene=scene_name(A, M), agents=A, map=M, dtype=dtype, backend=backend,
                                      measure=measure))
    if measures is not None:
        unknown = sorted(set(measures) - set(MEASURES))
        if unknown:
            raise ValueError(f"unknown measure(s) {unknown}; choose among {', '.join(MEASURES)}")
        items = [it for it in items if it["measure"] in measures]
    for i, it in enumerate(items):
        it["item"] = i
        it["tl"] = TINY_TL if tiny else N_TL
        it["steps"], it["nodes"], it["batch"] = N_STEPS, N_NODES, batch
        if batch > 1:
            it["scene"] += f"-B{batch}"
    return items


# ----------------------------------------------------------------------------------------------
# synthetic road-like scenes
def make_scene(A: int, M: int, n_tl: int = N_TL, T: int = N_STEPS, L: int = N_NODES, B: int = 1, seed: int = 0,
               device="cpu", dims=(29, 38, 5)):
    """Published-format inputs (fp32 attributes and poses) of B road-like scenes; see the module doc."""
    import torch
    import torch.nn.functional as F

    agent_dim, map_dim, tl_dim = dims
    g = torch.Generator().manual_seed(seed)

    def U(*shape, lo=0.0, hi=1.0):
        return torch.rand(*shape, generator=g) * (hi - lo) + lo

    def N(*shape, std=1.0):
        return torch.randn(*shape, generator=g) * std

    def ri(lo, hi, shape=()):
        return torch.randint(lo, hi, shape, generator=g)

    half = 100.0 * math.sqrt(M / 1024.0)  # ~200 m across for 1024 polylines
    spacing = max(20.0, half / 2.5)
    roads = torch.arange(-half, half + 1e-6, spacing)
    out = {k: [] for k in ("agent_valid", "agent_type", "agent_attr", "agent_pose", "map_valid", "map_attr",
                           "map_pose", "tl_valid", "tl_attr", "tl_pose")}
    for _ in range(B):
        # ---- map: lanes (both directions), road edges, crosswalks
        n_valid = max(1, int(round(M * float(U(1, lo=0.88, hi=0.96)))))
        kind = torch.multinomial(torch.tensor([0.70, 0.20, 0.10]), n_valid, replacement=True, generator=g)
        horizontal = U(n_valid) < 0.5
        road = roads[ri(0, len(roads), (n_valid,))]
        lane_off = torch.tensor([-5.25, -1.75, 1.75, 5.25])[ri(0, 4, (n_valid,))]
        edge_off = torch.where(U(n_valid) < 0.5, -7.5, 7.5)
        offset = torch.where(kind == 1, edge_off, lane_off)
        forward = torch.where(kind == 1, U(n_valid) < 0.5, offset > 0)  # right-hand traffic
        start = U(n_valid, lo=-half, hi=half - L)
        step = torch.where(kind == 2, 0.8, 1.0)  # crosswalk nodes 0.8 m apart, lanes 1 m
        along = torch.where(forward, 1.0, -1.0)
        # crosswalks: across the road near an intersection
        cw_start = road + (ri(0, 2, (n_valid,)) * 2 - 1) * 9.0
        base_h = torch.stack([start, road + offset], -1)  # horizontal road: y = road + offset
        base_v = torch.stack([road + offset, start], -1)
        base = torch.where(horizontal[:, None], base_h, base_v)
        cw_base_h = torch.stack([cw_start, road - 7.5], -1)
        cw_base_v = torch.stack([road - 7.5, cw_start], -1)
        base = torch.where((kind == 2)[:, None], torch.where(horizontal[:, None], cw_base_h, cw_base_v), base)
        direction = torch.where(horizontal[:, None], torch.stack([along, torch.zeros_like(along)], -1),
                                torch.stack([torch.zeros_like(along), along], -1))
        cw_dir = torch.where(horizontal[:, None], torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.0]))
        direction = torch.where((kind == 2)[:, None], cw_dir, direction)
        t = torch.arange(L, dtype=torch.float32)
        nodes = base[:, None] + direction[:, None] * (t[None, :, None] * step[:, None, None])
        nodes = nodes + N(n_valid, L, 2, std=0.05)
        yaw = torch.atan2(direction[:, 1], direction[:, 0]) + N(n_valid, std=0.01)
        n_nodes = torch.where(U(n_valid) < 0.85, torch.full((n_valid,), L), ri(2, L, (n_valid,)))
        n_nodes = torch.where(kind == 2, ri(4, 9, (n_valid,)), n_nodes)
        node_valid = t[None, :] < n_nodes[:, None]
        cos, sin = yaw.cos(), yaw.sin()
        rel = nodes - nodes[:, :1]
        local = torch.stack([cos[:, None] * rel[..., 0] + sin[:, None] * rel[..., 1],
                             -sin[:, None] * rel[..., 0] + cos[:, None] * rel[..., 1]], -1)
        seg = torch.diff(nodes, dim=1, append=nodes[:, -1:] + direction[:, None])
        seg_local = torch.stack([cos[:, None] * seg[..., 0] + sin[:, None] * seg[..., 1],
                                 -sin[:, None] * seg[..., 0] + cos[:, None] * seg[..., 1]], -1)
        m_attr = torch.empty(n_valid, L, map_dim)
        m_attr[..., 0:2] = local
        m_attr[..., 2:4] = seg_local / seg_local.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        m_attr[..., 4:15] = F.one_hot(kind * 3 + ri(0, 3, (n_valid,)), 11)[:, None].float()
        m_attr[..., 15:] = N(n_valid, L, map_dim - 15, std=0.5)
        m_attr = m_attr * node_valid[..., None]
        map_valid = torch.zeros(M, L, dtype=torch.bool)
        map_attr = torch.zeros(M, L, map_dim)
        map_pose = torch.zeros(M, 3)
        map_valid[:n_valid] = node_valid
        map_attr[:n_valid] = m_attr
        map_pose[:n_valid, :2] = nodes[:, 0]
        map_pose[:n_valid, 2] = yaw

        # ---- traffic lights: at lane starts
        lanes = torch.nonzero(kind == 0).flatten()
        lanes = lanes if len(lanes) else torch.arange(n_valid)
        tl_src = lanes[ri(0, len(lanes), (n_tl,))]
        tl_pose = map_pose[tl_src].clone()
        # a stop point near the lane start, never exactly on a map token (ties at the k-th neighbour
        # would let the backends' selections differ legitimately)
        tl_pose[:, :2] += N(n_tl, 2, std=0.5)
        tl_pose[:, 2] += N(n_tl, std=0.02)
        tl_valid = U(n_tl) < float(U(1, lo=0.6, hi=0.9))
        tl_attr = F.one_hot(ri(0, tl_dim, (n_tl,)), tl_dim).float() + N(n_tl, tl_dim, std=0.05)
        tl_attr = tl_attr * tl_valid[:, None]

        # ---- agents: vehicles/cyclists on lanes, pedestrians on edges and crosswalks
        n_agent = max(1, int(round(A * float(U(1, lo=0.80, hi=0.95)))))
        a_type = torch.multinomial(torch.tensor([0.7, 0.2, 0.1]), n_agent, replacement=True, generator=g)
        walk = torch.nonzero(kind != 0).flatten()
        walk = walk if len(walk) else torch.arange(n_valid)
        src = torch.where(a_type == 1, walk[ri(0, len(walk), (n_agent,))], lanes[ri(0, len(lanes), (n_agent,))])
        node = torch.minimum(ri(0, L, (n_agent,)), n_nodes[src] - 1)
        a_xy = nodes[src, node] + N(n_agent, 2, std=0.3)
        a_yaw = torch.where(a_type == 1, U(n_agent, lo=-math.pi, hi=math.pi), yaw[src] + N(n_agent, std=0.05))
        speed = torch.where(a_type == 0, U(n_agent, lo=0, hi=15), torch.where(a_type == 1, U(n_agent, hi=2),
                                                                              U(n_agent, hi=6)))
        first = torch.where(U(n_agent) < 0.8, torch.zeros(n_agent, dtype=torch.long), ri(1, T, (n_agent,)))
        ts = torch.arange(T)
        a_valid = ts[None, :] >= first[:, None]  # the current (last) step is always seen
        back = (T - 1 - ts).float()[None, :] * 0.1 * speed[:, None]  # metres behind, 10 Hz
        a_attr = torch.empty(n_agent, T, agent_dim)
        a_attr[..., 0] = -back + N(n_agent, T, std=0.05)
        a_attr[..., 1] = N(n_agent, T, std=0.05)
        a_attr[..., 2] = 1.0
        a_attr[..., 3] = N(n_agent, T, std=0.02)
        a_attr[..., 4] = speed[:, None] + N(n_agent, T, std=0.1)
        a_attr[..., 5:8] = F.one_hot(a_type, 3)[:, None].float()
        a_attr[..., 8:] = N(n_agent, T, agent_dim - 8, std=0.5)
        a_attr = a_attr * a_valid[..., None]
        agent_valid = torch.zeros(A, T, dtype=torch.bool)
        agent_type = torch.zeros(A, 3, dtype=torch.bool)
        agent_attr = torch.zeros(A, T, agent_dim)
        agent_pose = torch.zeros(A, 3)
        agent_valid[:n_agent] = a_valid
        agent_type[:n_agent] = F.one_hot(a_type, 3).bool()
        agent_attr[:n_agent] = a_attr
        agent_pose[:n_agent, :2] = a_xy
        agent_pose[:n_agent, 2] = a_yaw

        for k, v in (("agent_valid", agent_valid), ("agent_type", agent_type), ("agent_attr", agent_attr),
                     ("agent_pose", agent_pose), ("map_valid", map_valid), ("map_attr", map_attr),
                     ("map_pose", map_pose), ("tl_valid", tl_valid[None]), ("tl_attr", tl_attr[None]),
                     ("tl_pose", tl_pose[None])):
            out[k].append(v)
    return {k: torch.stack(v).to(device) for k, v in out.items()}


def next_step_inputs(scene: Dict[str, Any], seed: int) -> Dict[str, Any]:
    """The next step of a scene: agents moved along their heading, new attributes, lights changed."""
    import torch

    g = torch.Generator().manual_seed(seed)
    out = {}
    pose = scene["agent_pose"].cpu().clone()
    speed = scene["agent_attr"][:, :, -1, 4].cpu().clamp_min(0.0)
    pose[..., 0] += pose[..., 2].cos() * speed * 0.1
    pose[..., 1] += pose[..., 2].sin() * speed * 0.1
    out["agent_pose"] = pose
    attr = scene["agent_attr"].cpu()
    out["agent_attr"] = attr + torch.randn(attr.shape, generator=g) * 0.05 * (attr != 0)
    out["agent_valid"] = scene["agent_valid"].cpu().clone()
    out["agent_type"] = scene["agent_type"].cpu().clone()
    tl_valid = scene["tl_valid"].cpu().clone()
    flip = torch.rand(tl_valid.shape, generator=g) < 0.1
    out["tl_valid"] = tl_valid ^ flip
    out["tl_attr"] = scene["tl_attr"].cpu().roll(1, dims=-1)
    out["tl_pose"] = scene["tl_pose"].cpu().clone()
    device = scene["agent_pose"].device
    return {k: v.to(device) for k, v in out.items()}


STEP_KEYS = ("agent_valid", "agent_type", "agent_attr", "agent_pose", "tl_valid", "tl_attr", "tl_pose")
MAP_KEYS = ("map_valid", "map_attr", "map_pose")


# ----------------------------------------------------------------------------------------------
# measuring
class Worker:
    """Runs items in this process; keeps the models and the current scene between items."""

    def __init__(self, device: str, tiny: bool, warmup_ms: float = 25.0, rep_ms: float = 100.0, seed: int = 0,
                 threads: Optional[int] = None, cpu_triton: str = "first", first_scene: Optional[str] = None):
        import torch

        self.cpu_triton, self.first_scene = cpu_triton, first_scene

        self.torch = torch
        if threads is None and tiny and not str(device).startswith("cuda"):
            threads = 1  # tiny ops: threads only contend (10x slower on a busy 2-core machine)
        if threads:
            torch.set_num_threads(threads)
        self.device = torch.device(device)
        self.is_cuda = self.device.type == "cuda"
        self.tiny, self.warmup_ms, self.rep_ms, self.seed = tiny, warmup_ms, rep_ms, seed
        self._models: Dict[str, Any] = {}
        self._scene_key = None
        self._scene = None
        self._ref32: Dict[str, Any] = {}

    # ---------------------------------------------------------------- environment
    def meta(self) -> Dict[str, Any]:
        torch = self.torch
        meta = dict(device=self.device_name(), device_type=self.device.type, torch=torch.__version__,
                    cuda=torch.version.cuda, python=platform.python_version(), host=platform.node(),
                    tiny=self.tiny, seed=self.seed, warmup_ms=self.warmup_ms, rep_ms=self.rep_ms,
                    allow_tf32_matmul=bool(torch.backends.cuda.matmul.allow_tf32),
                    triton_interpret=os.environ.get("TRITON_INTERPRET") == "1")
        try:
            import triton

            meta["triton"] = triton.__version__
        except Exception as exc:  # noqa: BLE001
            meta["triton"] = f"not importable: {err_str(exc)}"
        try:
            import numpy

            meta["numpy"] = numpy.__version__
        except Exception:  # noqa: BLE001
            pass
        if self.is_cuda:
            p = torch.cuda.get_device_properties(self.device)
            meta.update(sm_count=p.multi_processor_count, memory_gib=round(p.total_memory / 2**30, 1),
                        capability=f"{p.major}.{p.minor}")
        try:
            meta["git"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                         text=True, timeout=10).stdout.strip()
        except Exception:  # noqa: BLE001
            pass
        meta["model_parameters"] = sum(p.numel() for p in self.model("reference").parameters())
        return meta

    def device_name(self) -> str:
        if self.is_cuda:
            return self.torch.cuda.get_device_name(self.device)
        return f"cpu-{platform.machine()}"

    # ---------------------------------------------------------------- models and scenes
    def model(self, backend: str):
        if backend not in self._models:
            import hptr

            torch = self.torch
            cfg = dict(TINY_MODEL) if self.tiny else {}
            if "reference" not in self._models:
                torch.manual_seed(self.seed)
                self._models["reference"] = hptr.HPTR(backend="reference", **cfg).to(self.device).eval()
            if backend != "reference":
                m = hptr.HPTR(backend=backend, **cfg)
                m.load_state_dict(self._models["reference"].state_dict())
                self._models[backend] = m.to(self.device).eval()
        return self._models[backend]

    def scene(self, item):
        key = (item["agents"], item["map"], item["tl"], item.get("batch", 1))
        if self._scene_key != key:
            self._scene = None
            self._ref32 = {}
            self._gc()
            self._scene = make_scene(item["agents"], item["map"], n_tl=item["tl"], B=item.get("batch", 1),
                                     seed=self.seed + item["agents"] + 7 * item["map"], device=self.device)
            self._scene_key = key
        return self._scene

    def _gc(self):
        gc.collect()
        if self.is_cuda:
            self.torch.cuda.synchronize()
            self.torch.cuda.empty_cache()

    def autocast(self, dtype: str):
        return self.torch.autocast(self.device.type, dtype=self.torch.bfloat16, enabled=dtype == "bf16")

    # ---------------------------------------------------------------- timing and memory
    def sync(self):
        if self.is_cuda:
            self.torch.cuda.synchronize()

    def time_once_ms(self, fn) -> float:
        self.sync()
        t0 = time.perf_counter()
        fn()
        self.sync()
        return (time.perf_counter() - t0) * 1e3

    def bench(self, fn: Callable[[], Any], estimate_ms: float) -> Dict[str, Any]:
        if self.is_cuda:
            import torch
            import triton.testing

            rep = max(self.rep_ms, 3.0 * estimate_ms)
            times = triton.testing.do_bench(fn, warmup=self.warmup_ms, rep=rep, return_mode="all")
            t = torch.tensor(times, dtype=torch.float64)
            return dict(ms=float(torch.median(t)), p20_ms=float(torch.quantile(t, 0.2)),
                        p80_ms=float(torch.quantile(t, 0.8)), n=len(times), rep_ms=rep)
        times = []
        t_end = time.perf_counter() + self.rep_ms / 1e3
        least = 1 if estimate_ms > 500 else 3  # a CPU smoke test: slow calls (the interpreter) once
        while len(times) < least or (time.perf_counter() < t_end and len(times) < 50):
            times.append(self.time_once_ms(fn))
        q = statistics.quantiles(times, n=5) if len(times) > 1 else [times[0]] * 4
        return dict(ms=statistics.median(times), p20_ms=q[0], p80_ms=q[3], n=len(times), clock="host")

    def peak_mib(self, fn) -> Optional[float]:
        if not self.is_cuda:
            return None
        torch = self.torch
        gc.collect()
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated(self.device)
        torch.cuda.reset_peak_memory_stats(self.device)
        out = fn()
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated(self.device) - base
        del out
        return peak / 2**20

    def mem_now(self) -> Tuple[int, int]:
        if not self.is_cuda:
            return 0, 0
        self.sync()
        return self.torch.cuda.memory_allocated(self.device), self.torch.cuda.memory_reserved(self.device)

    def measure_fn(self, fn, row: Dict[str, Any], warm: int = 2) -> None:
        """Warm up (compile, autotune), estimate, time, then measure the peak memory of one call."""
        if not self.is_cuda:
            warm = 1
        t_first = self.time_once_ms(fn)
        est = t_first
        for _ in range(max(0, warm - 1)):
            est = self.time_once_ms(fn)
        row["first_call_ms"] = round(t_first, 3)
        row.update(self.bench(fn, est))
        row["peak_mib"] = self.peak_mib(fn)

    # ---------------------------------------------------------------- items
    def run_item(self, item: Dict[str, Any]) -> Dict[str, Any]:
        row = dict(item)
        t0 = time.perf_counter()
        torch = self.torch
        try:
            refusal = self._unavailable(item)
            if refusal:
                row.update(status="unavailable", reason=refusal)
            else:
                getattr(self, "_m_" + item["measure"])(item, row)
                row.setdefault("status", "ok")
        except Exception as exc:  # noqa: BLE001 - every item is caught and recorded
            oom = isinstance(exc, getattr(torch.cuda, "OutOfMemoryError", ())) or "out of memory" in str(exc)
            refused = item["measure"].startswith("train") and "cannot run this call" in str(exc)
            row.update(status="oom" if oom else ("refused" if refused else "error"), error=err_str(exc),
                       traceback=traceback.format_exc(limit=6)[-2000:])
            if refused:
                row["reason"] = str(exc)
        finally:
            row["wall_s"] = round(time.perf_counter() - t0, 2)
        self._gc()
        return row

    def context_alive(self) -> Optional[str]:
        if not self.is_cuda:
            return None
        try:
            self.torch.cuda.synchronize()
            self.torch.zeros(1, device=self.device).add_(1).item()
            return None
        except Exception as exc:  # noqa: BLE001
            return err_str(exc)

    def triton_unavailable(self, item=None) -> Optional[str]:
        if self.is_cuda:
            return None
        if item is not None and self.cpu_triton == "first" and item["scene"] != self.first_scene:
            return (f"CPU: the Triton interpreter runs only the first scene ({self.first_scene}) of a smoke "
                    f"test (--cpu-triton all for every scene)")
        if self.cpu_triton == "none":
            return "CPU: --cpu-triton none"
        if not self.tiny:
            return ("the Triton backend runs on CPU only through its interpreter, too slow for the whole "
                    "model: add --tiny (and TRITON_INTERPRET=1)")
        if os.environ.get("TRITON_INTERPRET") != "1":
            return "CPU: the Triton backend needs TRITON_INTERPRET=1 set before triton is imported"
        return None

    def _unavailable(self, item) -> Optional[str]:
        if item["measure"] in ("stream_graphed", "offline_graphed", "train_graphed", "kernels") + COMPILED_MEASURES \
                and not self.is_cuda:
            return "CUDA graphs / CUDA kernels need a CUDA device"
        if item["backend"] == "triton":
            return self.triton_unavailable(item)
        return None

    def _inputs(self, item):
        s = self.scene(item)
        return s

    def _m_offline(self, item, row):
        model, inputs = self.model(item["backend"]), self._inputs(item)
        torch = self.torch

        def fn():
            with torch.no_grad(), self.autocast(item["dtype"]):
                return model(**inputs)

        self.measure_fn(fn, row)

    def _m_offline_graphed(self, item, row):
        from hptr.graphs import capture

        model, inputs = self.model(item["backend"]), self._inputs(item)
        self._measure_graph(item, row, lambda: capture(model, warmup=3, **inputs), inputs, model)

    def _measure_graph(self, item, row, make_graph, args, eager):
        """Capture make_graph() (its time and static memory into row), time replays of
        graphed(**args), compare one replay with eager(**args); returns (replayed, eager) outputs."""
        torch = self.torch
        # torch.cuda.graph empties the allocator's cache on entry: empty it first, or blocks cached
        # by the rows before would show as a negative growth of the reserved memory
        self._gc()
        alloc0, res0 = self.mem_now()
        t0 = time.perf_counter()
        with self.autocast(item["dtype"]):
            graphed = make_graph()
        self.sync()
        row["capture_s"] = round(time.perf_counter() - t0, 3)
        alloc1, res1 = self.mem_now()
        row["static_mib"] = (alloc1 - alloc0) / 2**20
        row["static_reserved_mib"] = (res1 - res0) / 2**20

        def fn():
            return graphed(**args)

        self.measure_fn(fn, row)
        row["derived_pins"] = len(getattr(graphed, "derived_pins", ()))
        row.update(self._profile_kernels("graph", fn))
        got = [t.clone() for t in graphed(**args)]
        with torch.no_grad(), self.autocast(item["dtype"]):
            want = eager(**args)
        row["graphed_vs_eager_rel_err"] = {n: _finite(rel_err(a, b)) for n, a, b in zip(("conf", "pred"), got[1:],
                                                                                        want[1:])}
        return got, want

    def _session(self, item, model, inputs):
        torch = self.torch
        with torch.no_grad(), self.autocast(item["dtype"]):
            return model.stream(*(inputs[k] for k in MAP_KEYS))

    def _m_stream(self, item, row):
        model, inputs = self.model(item["backend"]), self._inputs(item)
        torch = self.torch
        session = self._session(item, model, inputs)
        step = next_step_inputs(inputs, 1)
        args = {k: step[k] for k in STEP_KEYS}

        def fn():
            with torch.no_grad(), self.autocast(item["dtype"]):
                return session.step(**args)

        self.measure_fn(fn, row)
        with torch.no_grad(), self.autocast(item["dtype"]):
            got = session.step(**{k: inputs[k] for k in STEP_KEYS})
            want = model(**inputs)
        row["stream_vs_offline_rel_err"] = {n: _finite(rel_err(a, b)) for n, a, b in zip(("conf", "pred"), got[1:],
                                                                                          want[1:])}

    def _m_stream_graphed(self, item, row, compile=False):
        from hptr.graphs import capture_step

        model, inputs = self.model(item["backend"]), self._inputs(item)
        session = self._session(item, model, inputs)
        example = {k: inputs[k] for k in STEP_KEYS}
        step = next_step_inputs(inputs, 1)
        args = {k: step[k] for k in STEP_KEYS}
        got, want = self._measure_graph(item, row, lambda: capture_step(session, example, warmup=3, compile=compile),
                                        args, session.step)
        # compiled: inductor fuses and reorders floating-point work, so equal within rounding only
        row["graphed_equals_eager"] = all(bool(self.torch.equal(a, b)) for a, b in zip(got, want))

    def _m_stream_compiled_graphed(self, item, row):
        self._m_stream_graphed(item, row, compile=True)

    def _m_stream_frozen_graphed(self, item, row):
        self._m_stream_graphed(item, row, compile={"options": {"freezing": True}})

    def _m_offline_compiled_graphed(self, item, row):
        from hptr.graphs import capture

        model, inputs = self.model(item["backend"]), self._inputs(item)
        compiled = self.torch.compile(model, fullgraph=True, dynamic=False)  # compiled in the warm-up
        self._measure_graph(item, row, lambda: capture(compiled, warmup=3, **inputs), inputs, model)

    def _train_setup(self, item, row, capturable: bool):
        """(a train-mode copy of the item's model, its AdamW (lr 1e-6), the inputs) for the
        training measures; records the loss note and the backend the attention picks with grad."""
        torch = self.torch
        model = copy.deepcopy(self.model(item["backend"])).train()
        # fused on CUDA: the foreach path with capturable=True raises the bias corrections one tensor
        # at a time (2 pow launches per parameter, 542 kernels and 1.15 ms of a graphed HPTR step
        # on an H100, session 34), the fused kernel in a few launches; both backends get the same
        fused = self.device.type == "cuda"
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-6, capturable=capturable,
                                fused=fused)
        row["optimizer"] = "AdamW " + ("fused" if fused else "foreach") + (", capturable" if capturable else "")
        row["loss"] = TRAIN_LOSS_NOTE
        try:
            attn = model.intra_map[0].cross_attn
            q = torch.zeros(1, 1, attn.d_model, device=self.device, requires_grad=True)
            with self.autocast(item["dtype"]):
                row["attention_backend_with_grad"] = attn.explain_backend(q, k=36).chosen
        except Exception as exc:  # noqa: BLE001
            row["attention_backend_with_grad"] = f"refused: {err_str(exc)}"
        return model, opt, self._inputs(item)

    def _m_train(self, item, row, compile: bool = False):
        model, opt, inputs = self._train_setup(item, row, capturable=False)
        net = self.torch.compile(model, fullgraph=True, dynamic=False) if compile else model
        state = {}

        def forward():
            with self.autocast(item["dtype"]):
                state["loss"] = _train_loss(net(**inputs))

        def backward():
            state.pop("loss").backward()

        def optimizer():
            opt.step()
            opt.zero_grad(set_to_none=True)

        phases = (("forward", forward), ("backward", backward), ("optimizer", optimizer))

        def fn():
            for _, phase in phases:
                phase()

        if compile:
            t0 = time.perf_counter()
            fn()  # compiles forward and backward
            self.sync()
            row["compile_s"] = round(time.perf_counter() - t0, 3)
        self.measure_fn(fn, row)
        row.update(self._profile_host("eager", fn))  # why an eager step takes what it takes
        if self.is_cuda and not compile:  # the device time of each phase (a graph's replay hides them)
            for name, phase in phases:
                row.update(self._profile_kernels(name, phase))
        row["params_finite_after"] = all(bool(self.torch.isfinite(p).all()) for p in model.parameters())

    def _m_train_compiled(self, item, row):
        """The eager training step with the model compiled by torch.compile (inductor, fullgraph,
        static shapes; forward and backward through AOTAutograd): what a user whose batches vary
        in size can do instead of a CUDA graph. AdamW stays eager (foreach)."""
        self._m_train(item, row, compile=True)

    def _m_train_graphed(self, item, row, compile: bool = False):
        from hptr.graphs import capture_train_step

        torch = self.torch
        model, opt, inputs = self._train_setup(item, row, capturable=True)
        # the compiled module shares the model's parameters, which the optimizer updates
        net = torch.compile(model, fullgraph=True, dynamic=False) if compile else model
        torch.cuda.synchronize()
        before = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        with self.autocast(item["dtype"]):
            step = capture_train_step(net, opt, _train_loss, warmup=3, **inputs)
        torch.cuda.synchronize()
        row["capture_s"] = round(time.perf_counter() - t0, 3)
        row["capture_peak_mib"] = (torch.cuda.max_memory_allocated() - before) / 2**20
        row["static_mib"] = (torch.cuda.memory_allocated() - before) / 2**20
        self.measure_fn(step.replay, row)
        row.update(self._profile_kernels("graph", step.replay))  # where the backward's time goes
        row["params_finite_after"] = all(bool(torch.isfinite(p).all()) for p in model.parameters())

    def _m_train_compiled_graphed(self, item, row):
        self._m_train_graphed(item, row, compile=True)

    def _m_check(self, item, row):
        """Both backends' offline outputs vs the reference backend in fp32 on the same weights."""
        torch = self.torch
        inputs = self._inputs(item)
        if "ref32" not in self._ref32:
            with torch.no_grad():
                self._ref32["ref32"] = [t.float() for t in self.model("reference")(**inputs)]
        valid32, conf32, pred32 = self._ref32["ref32"]
        backends = [b for b in BACKENDS if b != "reference" or item["dtype"] != "fp32"]
        row["rel_err_vs_reference_fp32"] = {}
        for backend in backends:
            why = self.triton_unavailable(item) if backend == "triton" else None
            if why:
                row["rel_err_vs_reference_fp32"][backend] = dict(unavailable=why)
                continue
            try:
                model = self.model(backend)
                with torch.no_grad(), self.autocast(item["dtype"]):
                    valid, conf, pred = model(**inputs)
                    session = model.stream(*(inputs[k] for k in MAP_KEYS))
                    s_valid, s_conf, s_pred = session.step(**{k: inputs[k] for k in STEP_KEYS})
                row["rel_err_vs_reference_fp32"][backend] = dict(
                    conf=_finite(rel_err(conf, conf32)), pred=_finite(rel_err(pred, pred32)),
                    valid_equal=bool(torch.equal(valid, valid32)),
                    stream_equals_offline=bool(torch.equal(s_pred, pred) and torch.equal(s_conf, conf)),
                    finite=bool(torch.isfinite(pred).all() and torch.isfinite(conf).all()))
            except Exception as exc:  # noqa: BLE001
                row["rel_err_vs_reference_fp32"][backend] = dict(error=err_str(exc))
        bound = 1e-4 if item["dtype"] == "fp32" else 5e-2
        tri = row["rel_err_vs_reference_fp32"].get("triton", {})
        row["bound"] = bound
        if "unavailable" in tri:
            row["status"] = "ok"
        elif "error" in tri:
            row.update(status="error", error="triton: " + tri["error"])
        elif tri:
            errs = [tri["conf"], tri["pred"]]
            ok = all(isinstance(e, float) and e <= bound for e in errs) and tri["valid_equal"] and tri["finite"]
            row["status"] = "ok" if ok else "mismatch"
        row["pred_norm"] = float(pred32.double().norm())

    def _m_kernels(self, item, row):
        """CUDA kernels per eager call (profiler): the launch count behind the small-batch latency."""
        torch = self.torch
        from torch.profiler import ProfilerActivity, profile

        model, inputs = self.model(item["backend"]), self._inputs(item)
        session = self._session(item, model, inputs)
        args = {k: inputs[k] for k in STEP_KEYS}
        calls = {
            "stream": lambda: session.step(**args),
            "offline": lambda: model(**inputs),
        }
        for name, call in calls.items():
            with torch.no_grad(), self.autocast(item["dtype"]):
                call()
                row.update(self._profile_kernels(name, call))

    def _profile_kernels(self, name: str, call) -> Dict:
        """The CUDA kernels of one call (profiler): count, summed device time, the top ones by time."""
        return kernel_profile(self, call, n=25, prefix=f"{name}_")

    def _profile_host(self, name: str, call) -> Dict:
        """The host side of one call on an idle GPU: the time until the call returns (``host_ms``;
        near the step's time when the host bounds it), the CUDA runtime's launches and blocking
        calls (synchronisations, device-to-host copies) and the aten ops that take the most CPU."""
        torch = self.torch
        if not self.is_cuda:
            return {}
        from torch.profiler import ProfilerActivity, profile

        try:
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            call()
            host_ms = (time.perf_counter() - t0) * 1e3
            torch.cuda.synchronize()
            with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
                call()  # (no synchronize inside: it would count as the call's own blocking call)
            torch.cuda.synchronize()
            runtime: Dict[str, int] = {}
            ops: Dict[str, List[float]] = {}
            for e in prof.events():
                if e.device_type != torch.autograd.DeviceType.CPU:
                    continue
                if e.name.startswith(("cuda", "cu")) and not e.name.startswith("cudnn"):
                    runtime[e.name] = runtime.get(e.name, 0) + 1
                elif e.name.startswith("aten::"):
                    ops.setdefault(e.name, []).append(float(e.self_cpu_time_total))
        except Exception as exc:  # noqa: BLE001 - a profiler failure costs this record only
            return {f"{name}_host_error": err_str(exc)}
        blocking = {k: v for k, v in runtime.items() if "Synchronize" in k or "Memcpy" in k}
        top = sorted(ops.items(), key=lambda kv: -sum(kv[1]))[:10]
        return {f"{name}_host_ms": round(host_ms, 3),
                f"{name}_aten_ops": sum(len(v) for v in ops.values()),
                f"{name}_launches": sum(v for k, v in runtime.items() if "Launch" in k),
                f"{name}_blocking_calls": blocking,
                f"{name}_top_host_ops": [{"name": k, "calls": len(v), "self_us": round(sum(v), 1)} for k, v in top]}


def rel_err(a, b) -> float:
    import torch

    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    if a.shape != b.shape:
        return math.inf
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        return math.inf
    nb = float(b.norm())
    nd = float((a - b).norm())
    if nb == 0.0:
        return 0.0 if nd == 0.0 else math.inf
    return nd / nb


# ----------------------------------------------------------------------------------------------
# the child process: items from --start on, one event line each
def _fault(i: int) -> None:
    """Testing the driver: BENCH_HPTR_FAULT="crash:3,hang:5,lost:7" misbehaves on those items."""
    spec = os.environ.get("BENCH_HPTR_FAULT", "")
    for part in filter(None, spec.split(",")):
        kind, _, idx = part.partition(":")
        if idx.strip() == str(i):
            if kind == "crash":
                os._exit(7)
            if kind == "hang":
                time.sleep(3600)
            if kind == "lost":
                raise SystemExit(3)


def worker_main(args) -> int:
    events = open(args.events, "a", buffering=1)

    def emit(obj):
        events.write(json.dumps(obj, default=_json_default) + "\n")
        events.flush()

    items = plan(args.quick, args.tiny, args.device, measures=args.measures, dtypes=args.dtypes,
                 scenes=args.scenes, batch=args.batch, backends=args.backends)
    w = Worker(args.device, args.tiny, warmup_ms=args.warmup_ms, rep_ms=args.rep_ms, seed=args.seed,
               threads=args.threads, cpu_triton=args.cpu_triton, first_scene=items[0]["scene"] if items else None)
    if args.start == 0 or args.emit_meta:
        try:
            emit({"event": "meta", "meta": w.meta()})
        except Exception as exc:  # noqa: BLE001
            emit({"event": "meta", "meta": {"error": err_str(exc)}})
    for item in items[args.start:]:
        if args.deadline and time.time() > args.deadline:
            emit({"event": "row", "row": dict(item, status="skipped", reason="the run's time budget was spent")})
            continue
        emit({"event": "start", "item": item["item"], "t": time.time()})
        _fault(item["item"])
        print(f"[bench_hptr worker] item {item['item']}: {item['scene']} {item['dtype']} {item['backend']} "
              f"{item['measure']}", flush=True)
        row = w.run_item(item)
        emit({"event": "row", "row": row})
        if row["status"] not in ("ok", "unavailable", "skipped", "mismatch"):
            dead = w.context_alive()
            if dead:
                emit({"event": "context_lost", "item": item["item"], "error": dead})
                return 3
    emit({"event": "done"})
    return 0


# ----------------------------------------------------------------------------------------------
# the driver
class Results:
    def __init__(self, out_dir: Path, meta: Dict[str, Any], items: List[Dict[str, Any]]):
        self.out_dir, self.meta, self.items = out_dir, meta, items
        self.rows: Dict[int, Dict[str, Any]] = {}
        self.path: Optional[Path] = None
        self.t0 = time.time()

    def set_meta(self, meta):
        self.meta.update(meta)

    def add(self, row: Dict[str, Any]) -> None:
        self.rows[row["item"]] = row
        log(f"{len(self.rows)}/{len(self.items)} t={time.time() - self.t0:.0f}s  {row_line(row)}")
        self.write()

    def ordered(self) -> List[Dict[str, Any]]:
        return [self.rows[i] for i in sorted(self.rows)]

    def write(self) -> Path:
        name = slugify(self.meta.get("device", "device")) + "-hptr.json"
        self.path = self.out_dir / name
        doc = {
            "meta": self.meta,
            "notes": {
                "train_loss": TRAIN_LOSS_NOTE,
                "bf16": "torch.autocast(device, bfloat16) around the fp32 model, entered inside every timed call",
                "timing": "median of triton.testing.do_bench(fn, warmup=25, rep=max(100, 3 x call time)) "
                          "(CUDA events); CPU: host clock",
                "memory": "peak_mib = max_memory_allocated after reset - memory_allocated before the call; "
                          "static_mib (graphed step) = memory_allocated growth of the capture (static inputs, "
                          "map copy, live graph tensors); static_reserved_mib = the pool's reserved growth",
                "stream_graphed": "hptr.graphs.capture_step; each timed call copies the 7 step inputs into the "
                                  "static buffers and replays",
            },
            "rows": self.ordered(),
            "summary": summarize(self.ordered()),
        }
        atomic_write_json(self.path, doc)
        return self.path


def row_line(r: Dict[str, Any]) -> str:
    head = f"{r['scene']} {r['dtype']} {r['backend']} {r['measure']}: {r['status']}"
    if r["status"] in ("ok", "mismatch"):
        if r["measure"] == "check":
            errs = r.get("rel_err_vs_reference_fp32", {})
            return head + "  " + ", ".join(f"{b} pred {_fmt_err(e.get('pred'))}" for b, e in errs.items() if "pred" in e)
        if r["measure"] == "kernels":
            return head + f"  stream {r.get('stream_kernels')} kernels, offline {r.get('offline_kernels')}"
        peak = r.get("peak_mib")
        return head + f"  {r.get('ms', float('nan')):.3f} ms" + (f", peak {peak:.0f} MiB" if peak is not None else "")
    return head + "  " + str(r.get("reason") or r.get("error") or "")[:300]


def _fmt_err(e) -> str:
    return f"{e:.1e}" if isinstance(e, float) else str(e)


def _spawn(args_list: List[str], log_path: Path):
    logf = open(log_path, "a")
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), *args_list], stdout=logf,
                            stderr=subprocess.STDOUT, cwd=str(ROOT), env=env, start_new_session=True)
    return proc, logf


def _kill(proc) -> None:
    import signal

    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the child's own session: it and anything it started
    except (ProcessLookupError, PermissionError):
        try:
            proc.kill()
        except ProcessLookupError:
            pass
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        pass


def _tail(path: Path, n: int = 1500) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def run(out_dir, quick: bool = False, *, device: Optional[str] = None, tiny: bool = False,
        budget_s: Optional[float] = None, item_timeout_s: Optional[float] = None, isolate: Optional[bool] = None,
        warmup_ms: float = 25.0, rep_ms: float = 100.0, seed: int = 0, print_table: bool = True,
        threads: Optional[int] = None, cpu_triton: str = "first",
        measures: Optional[Sequence[str]] = None, dtypes: Sequence[str] = DTYPES,
        scenes: Optional[Sequence[Tuple[int, int]]] = None, batch: int = 1,
        backends: Sequence[str] = BACKENDS) -> List[Dict[str, Any]]:
    """Run the benchmark; write ``<out_dir>/<gpu>-hptr.json``; return the rows (one per item).

    ``device``: "cuda" (default when available) or "cpu".
    ``quick``: 64 and 256 agents on 1024 map polylines. ``budget_s`` (default 300 quick, 540
    full; CPU 1800): no item starts after it is spent (they are recorded as skipped).
    ``isolate`` (default: on CUDA): items run in a child process, restarted past a crash.
    CPU only: ``threads`` (torch threads; default 1 with ``tiny``), ``cpu_triton`` ("first":
    the Triton interpreter runs the first scene only, "all", "none"; needs ``tiny``).
    ``measures``: run only those (see ``MEASURES``); ``dtypes``: among "bf16", "fp32";
    ``scenes``, ``batch``, ``backends``: see :func:`plan`.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if device is None:
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    cuda = device.startswith("cuda")
    if budget_s is None:
        budget_s = (300.0 if quick else 540.0) if cuda else 1800.0
    if item_timeout_s is None:
        item_timeout_s = 200.0 if cuda else 900.0
    if isolate is None:
        isolate = cuda
    if not cuda and tiny and "triton" not in sys.modules and "TRITON_INTERPRET" not in os.environ:
        os.environ["TRITON_INTERPRET"] = "1"  # before anything imports triton (CPU smoke test of the kernels)
    items = plan(quick, tiny, device, measures=measures, dtypes=dtypes, scenes=scenes, batch=batch,
                 backends=backends)
    meta = dict(started=time.strftime("%Y-%m-%d %H:%M:%S"), quick=quick, tiny=tiny, batch=batch, budget_s=budget_s,
                item_timeout_s=item_timeout_s, isolate=isolate, n_items=len(items), device_arg=device)
    res = Results(out_dir, meta, items)
    deadline = time.time() + budget_s
    log(f"{len(items)} items, budget {budget_s:.0f} s, device {device}, out {out_dir}")
    if isolate:
        _run_isolated(res, items, out_dir, device, quick, tiny, deadline, item_timeout_s, warmup_ms, rep_ms, seed,
                      threads, cpu_triton, measures, dtypes, scenes, batch, backends)
    else:
        w = Worker(device, tiny, warmup_ms=warmup_ms, rep_ms=rep_ms, seed=seed, threads=threads,
                   cpu_triton=cpu_triton, first_scene=items[0]["scene"] if items else None)
        res.set_meta(w.meta())
        for item in items:
            if time.time() > deadline:
                res.add(dict(item, status="skipped", reason="the run's time budget was spent"))
                continue
            res.add(w.run_item(item))
    res.meta["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    res.meta["wall_s"] = round(time.time() - res.t0, 1)
    path = res.write()
    rows = res.ordered()
    if print_table:
        print(format_table(rows, res.meta), flush=True)
        log(f"wrote {path}")
    return rows


def _run_isolated(res: Results, items, out_dir: Path, device, quick, tiny, deadline, item_timeout_s,
                  warmup_ms, rep_ms, seed, threads=None, cpu_triton="first", measures=None,
                  dtypes=DTYPES, scenes=None, batch=1, backends=BACKENDS) -> None:
    events_path = out_dir / EVENTS_NAME
    log_path = out_dir / LOG_NAME
    events_path.write_text("")
    pos = 0
    start = 0
    restarts = 0
    barren = 0  # consecutive workers that failed before starting an item
    while start < len(items) and restarts <= 8 and barren < 2:
        argv = ["--worker", "--events", str(events_path), "--start", str(start), "--device", device,
                "--seed", str(seed), "--warmup-ms", str(warmup_ms), "--rep-ms", str(rep_ms),
                "--deadline", str(deadline), "--cpu-triton", cpu_triton]
        argv += ["--threads", str(threads)] if threads else []
        argv += ["--measures", ",".join(measures)] if measures is not None else []
        argv += ["--dtypes", ",".join(dtypes), "--batch", str(batch), "--backends", ",".join(backends)]
        argv += ["--scenes", ",".join(f"{a}x{m}" for a, m in scenes)] if scenes is not None else []
        argv += ["--quick"] * quick + ["--tiny"] * tiny + ["--emit-meta"] * (not res.meta.get("device"))
        proc, logf = _spawn(argv, log_path)
        current, t_item, progressed, killed, started = None, time.time(), False, None, False
        while True:
            with open(events_path) as f:
                f.seek(pos)
                chunk = f.read()
            lines = chunk.split("\n")
            pos += len(chunk) - len(lines[-1])  # keep a partial last line for the next read
            for line in lines[:-1]:
                if not line.strip():
                    continue
                ev = json.loads(line)
                kind = ev["event"]
                if kind == "meta":
                    res.set_meta(ev["meta"])
                elif kind == "start":
                    current, t_item, started = ev["item"], time.time(), True
                elif kind == "row":
                    res.add(ev["row"])
                    current, progressed = None, True
                    start = ev["row"]["item"] + 1
                elif kind == "context_lost":
                    log(f"CUDA context lost after item {ev['item']}: {ev['error']}; restarting the worker")
            if proc.poll() is not None:
                break
            now = time.time()
            if current is not None and now - t_item > item_timeout_s:
                killed = f"timeout: the item ran past {item_timeout_s:.0f} s (worker killed)"
                break
            if now > deadline + 60:
                killed = "timeout: the run's time budget was spent while this item ran (worker killed)"
                break
            time.sleep(0.2)
        if killed:
            _kill(proc)
        logf.close()
        rc = proc.returncode
        # rows written just before the exit
        with open(events_path) as f:
            f.seek(pos)
            chunk = f.read()
        pos += len(chunk)
        for line in chunk.splitlines():
            if line.strip():
                ev = json.loads(line)
                if ev["event"] == "row":
                    res.add(ev["row"])
                    current, progressed = None, True
                    start = ev["row"]["item"] + 1
                elif ev["event"] == "meta":
                    res.set_meta(ev["meta"])
        if start >= len(items):
            break
        if killed or current is not None:
            bad = current if current is not None else start
            status = "timeout" if killed else "crashed"
            res.add(dict(items[bad], status=status, error=killed or f"worker exited with code {rc} in this item",
                         log_tail=_tail(log_path)))
            start = bad + 1
        elif rc != 0 and not progressed:
            res.add(dict(items[start], status="crashed", error=f"worker exited with code {rc} before any row",
                         log_tail=_tail(log_path)))
            start += 1
        barren = 0 if (progressed or started) else barren + 1
        restarts += 1
        if time.time() > deadline:
            break
    for item in items:
        if item["item"] not in res.rows:
            res.add(dict(item, status="skipped", reason="not reached (time budget or worker restarts)"))
    # $OUT returns few files: the events were only transport; the log matters when something broke
    events_path.unlink(missing_ok=True)
    if all(r["status"] in ("ok", "unavailable", "skipped", "refused") for r in res.rows.values()):
        log_path.unlink(missing_ok=True)


# ----------------------------------------------------------------------------------------------
# summary and table
def _index(rows):
    return {(r["scene"], r["dtype"], r["backend"], r["measure"]): r for r in rows}


def _ms(idx, *key) -> Optional[float]:
    r = idx.get(key)
    return r.get("ms") if r and r.get("status") == "ok" else None


def _ok_value(idx, scene, dtype, backend, measure, key) -> Optional[float]:
    r = idx.get((scene, dtype, backend, measure))
    return r.get(key) if r and r.get("status") == "ok" else None


def summarize(rows: List[Dict[str, Any]]) -> Dict[str, Any]:
    idx = _index(rows)
    scenes = []
    for r in rows:
        if (r["scene"], r["agents"], r["map"]) not in scenes:
            scenes.append((r["scene"], r["agents"], r["map"]))
    speedups = []
    for scene, A, M in scenes:
        for dtype in DTYPES:
            for measure in ("offline", "offline_graphed", "stream", "stream_graphed") + COMPILED_MEASURES + TRAIN_MEASURES:
                t, ref = _ms(idx, scene, dtype, "triton", measure), _ms(idx, scene, dtype, "reference", measure)
                if t is None and ref is None:
                    continue
                entry = dict(scene=scene, agents=A, map=M, dtype=dtype, measure=measure, triton_ms=t, reference_ms=ref,
                             speedup=(ref / t) if t and ref else None)
                if measure in ("stream_graphed", "offline_graphed") + COMPILED_MEASURES:
                    eager_ref = _ms(idx, scene, dtype, "reference", measure.split("_")[0])
                    entry["speedup_vs_reference_eager"] = (eager_ref / t) if t and eager_ref else None
                pt, pr = (_ok_value(idx, scene, dtype, b, measure, "peak_mib") for b in ("triton", "reference"))
                if pt is not None and pr:
                    entry.update(triton_peak_mib=pt, reference_peak_mib=pr, memory_ratio=pt / pr)
                speedups.append(entry)

    def find(measure, dtype="bf16", A=None, M=None):
        cands = [e for e in speedups if e["measure"] == measure and e["dtype"] == dtype
                 and (A is None or e["agents"] == A) and (M is None or e["map"] == M)]
        return cands[0] if cands else None

    A0 = min((A for _, A, _ in scenes), default=None)
    M0 = min((M for _, _, M in scenes), default=None)
    targets = []

    def target(name, value, limit, better, note=""):
        ok = None if value is None else (value <= limit if better == "le" else value >= limit)
        targets.append(dict(target=name, value=value, limit=limit, ok=ok, note=note))

    g = find("stream_graphed", A=A0, M=M0)
    e = find("stream", A=A0, M=M0)
    o = find("offline", A=A0, M=M0)
    og = find("offline_graphed", A=A0, M=M0)
    tr = find("train", A=A0, M=M0)
    tg = find("train_graphed", A=A0, M=M0)
    cg = find("stream_compiled_graphed", A=A0, M=M0)
    fg = find("stream_frozen_graphed", A=A0, M=M0)
    target(f"streaming step, graphed, {A0} agents, bf16 <= 1 ms", g and g["triton_ms"], TARGETS["stream_ms"], "le")
    target(f"streaming step, compiled and graphed, {A0} agents, bf16 <= 1 ms", cg and cg["triton_ms"],
           TARGETS["stream_ms"], "le", "torch.compile (inductor) of the step, then captured")
    target(f"streaming step, frozen, compiled and graphed, {A0} agents, bf16 <= 1 ms", fg and fg["triton_ms"],
           TARGETS["stream_ms"], "le", "the same with inductor's freezing (weights folded into constants)")
    target(f"streaming step, eager, {A0} agents, bf16 <= 1 ms", e and e["triton_ms"], TARGETS["stream_ms"], "le",
           "for information: the eager step is launch-bound")
    target(f"offline forward, {A0} agents, bf16 <= 3 ms", o and o["triton_ms"], TARGETS["offline_ms"], "le")
    target(f"offline forward, graphed, {A0} agents, bf16 <= 3 ms", og and og["triton_ms"], TARGETS["offline_ms"],
           "le", "a fixed-size scene as a CUDA graph")
    ocg = find("offline_compiled_graphed", A=A0, M=M0)
    target(f"offline forward, compiled and graphed, {A0} agents, bf16 <= 3 ms", ocg and ocg["triton_ms"],
           TARGETS["offline_ms"], "le", "torch.compile (inductor) of the model, then captured")
    target("streaming step >= 10x reference (graphed triton vs eager reference)",
           g and g.get("speedup_vs_reference_eager"), TARGETS["speedup_infer"], "ge")
    target("streaming step >= 10x reference (both graphed)", g and g.get("speedup"), TARGETS["speedup_infer"], "ge")
    target("offline forward >= 10x reference", o and o.get("speedup"), TARGETS["speedup_infer"], "ge")
    target("training step >= 3x faster", tr and tr.get("speedup"), TARGETS["speedup_train"], "ge")
    target("training step <= 1/3 of the memory", tr and tr.get("memory_ratio"), TARGETS["memory_train"], "le")
    target("training step, graphed (both backends), >= 3x faster", tg and tg.get("speedup"), TARGETS["speedup_train"],
           "ge", "hptr.graphs.capture_train_step: forward, loss, backward, AdamW step as one CUDA graph")
    tc = find("train_compiled", A=A0, M=M0)
    target("training step, compiled (both backends), >= 3x faster", tc and tc.get("speedup"), TARGETS["speedup_train"],
           "ge", "torch.compile of the model (inductor), forward and backward; AdamW eager")
    tcg = find("train_compiled_graphed", A=A0, M=M0)
    target("training step, compiled and graphed (both backends), >= 3x faster", tcg and tcg.get("speedup"),
           TARGETS["speedup_train"], "ge", "torch.compile of the model, then the whole step as one CUDA graph")
    target("training step, compiled, <= 1/3 of the memory", tc and tc.get("memory_ratio"), TARGETS["memory_train"],
           "le")

    scaling = []
    for backend in BACKENDS:
        for dtype in DTYPES:
            for measure in ("offline", "offline_graphed", "stream", "stream_graphed", "train"):
                for M in sorted({m for _, _, m in scenes}):
                    pts = sorted((A, _ms(idx, s, dtype, backend, measure)) for s, A, m in scenes if m == M)
                    pts = [(A, t) for A, t in pts if t is not None]
                    if len(pts) < 2:
                        continue
                    (a0, t0), (a1, t1) = pts[0], pts[-1]
                    marg = [round((tb - ta) / (ab - aa) * 1e3, 2) for (aa, ta), (ab, tb) in zip(pts, pts[1:])]
                    scaling.append(dict(backend=backend, dtype=dtype, measure=measure, map=M, points=pts,
                                        time_ratio=t1 / t0, agent_ratio=a1 / a0,
                                        marginal_us_per_agent=marg,
                                        at_most_linear=t1 / t0 <= 1.1 * a1 / a0))
    status = {}
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
    return dict(status_counts=status, speedups=speedups, targets=targets, scaling=scaling)


def _f(x, spec=".2f", none="-"):
    if x is None:
        return none
    if isinstance(x, str):
        return x
    return format(x, spec)


def format_table(rows: List[Dict[str, Any]], meta: Dict[str, Any]) -> str:
    s = summarize(rows)
    lines = [f"HPTR whole model on {meta.get('device', '?')} (torch {meta.get('torch', '?')}, "
             f"triton {meta.get('triton', '?')}); ms = median; peak = extra MiB",
             f"{'scene':<12} {'dtype':<5} {'measure':<23} {'reference':>10} {'triton':>9} {'speedup':>8} "
             f"{'ref MiB':>8} {'tri MiB':>8}"]
    idx = _index(rows)
    for e in s["speedups"]:
        rr = idx.get((e["scene"], e["dtype"], "reference", e["measure"])) or {}
        rt = idx.get((e["scene"], e["dtype"], "triton", e["measure"])) or {}

        def cell(r, key="ms"):
            if not r:
                return "-"
            if r.get("status") != "ok":
                return {"unavailable": "n/a"}.get(r.get("status"), r.get("status", "?"))
            return _f(r.get(key), ".3f" if key == "ms" and (r.get(key) or 0) < 10 else ".1f")

        lines.append(f"{e['scene']:<12} {e['dtype']:<5} {e['measure']:<23} {cell(rr):>10} {cell(rt):>9} "
                     f"{_f(e['speedup'], '.1f' if (e['speedup'] or 0) >= 1 else '.3f'):>8} "
                     f"{cell(rr, 'peak_mib'):>8} {cell(rt, 'peak_mib'):>8}")
    for r in rows:  # items without a pair (both failed) still show
        if r["status"] not in ("ok", "unavailable", "skipped") and r["measure"] not in ("check",):
            lines.append(f"  {r['scene']} {r['dtype']} {r['backend']} {r['measure']}: {r['status']}: "
                         f"{str(r.get('error') or r.get('reason'))[:160]}")
    checks = [r for r in rows if r["measure"] == "check" and r["status"] not in ("unavailable", "skipped")]
    for r in checks:
        errs = r.get("rel_err_vs_reference_fp32", {})
        lines.append(f"check {r['scene']} {r['dtype']}: {r['status']}; rel err vs reference fp32: " + ", ".join(
            (f"{b} conf {_fmt_err(v.get('conf'))} pred {_fmt_err(v.get('pred'))}" if "conf" in v else
             f"{b} {'n/a' if 'unavailable' in v else 'error: ' + str(v.get('error'))[:100]}") for b, v in errs.items()))
    for r in rows:
        if r["measure"] == "kernels" and r["status"] == "ok":
            lines.append(f"kernels {r['scene']} {r['dtype']} {r['backend']}: eager step {r.get('stream_kernels')} "
                         f"({r.get('stream_kernel_us')} us of kernels), offline {r.get('offline_kernels')} "
                         f"({r.get('offline_kernel_us')} us)")
    for sc in s["scaling"]:
        if sc["dtype"] == "bf16" and sc["measure"] in ("offline", "offline_graphed", "stream_graphed", "train"):
            lines.append(f"scaling {sc['backend']} {sc['measure']} bf16 map {sc['map']}: x{sc['time_ratio']:.2f} time "
                         f"for x{sc['agent_ratio']:.0f} agents; marginal us/agent {sc['marginal_us_per_agent']}")
    for t in s["targets"]:
        mark = {True: "PASS", False: "MISS", None: "n/a "}[t["ok"]]
        lines.append(f"[{mark}] {t['target']}: {_f(t['value'], '.3f')}")
    lines.append("status: " + ", ".join(f"{k} {v}" for k, v in sorted(s["status_counts"].items())))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
def _comma_list(what: str, allowed: Sequence[str]):
    """An argparse type: a non-empty comma list of names among ``allowed``."""

    def parse(value: str) -> List[str]:
        names = [n.strip() for n in value.split(",") if n.strip()]
        if not names or any(n not in allowed for n in names):
            raise argparse.ArgumentTypeError(f"{what} must be among {', '.join(allowed)}, got {value!r}")
        return names

    return parse


_dtype_list = _comma_list("dtypes", DTYPES)
_backend_list = _comma_list("backends", BACKENDS)


def _scene_list(text: str) -> List[Tuple[int, int]]:
    """"64x4096,512x1024" -> [(64, 4096), (512, 1024)] (argparse type of --scenes)."""
    scenes = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        agents, sep, polylines = part.lower().partition("x")
        if not (sep and agents.isdigit() and polylines.isdigit() and int(agents) > 0 and int(polylines) > 0):
            raise argparse.ArgumentTypeError(f"--scenes: expected AGENTSxPOLYLINES like 64x4096, got {part!r}")
        scenes.append((int(agents), int(polylines)))
    if not scenes:
        raise argparse.ArgumentTypeError("--scenes: give at least one AGENTSxPOLYLINES")
    return scenes


_measure_list = _comma_list("measures", MEASURES)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=os.environ.get("OUT", "/tmp/bench_hptr"),
                   help="output folder (default $OUT, else /tmp/bench_hptr)")
    p.add_argument("--device", default=None, help="cuda (default when available) or cpu")
    p.add_argument("--quick", action="store_true", help="64 and 256 agents, 1024 map polylines only")
    p.add_argument("--tiny", action="store_true", help="tiny scenes and model (hidden 64) for a CPU smoke test; "
                   "on CPU it also runs the Triton backend through the interpreter")
    p.add_argument("--budget-s", type=float, default=None, help="wall-clock budget (default 300 quick / 540 full "
                   "on CUDA, 1800 on CPU)")
    p.add_argument("--item-timeout-s", type=float, default=None, help="seconds per item (default 200 CUDA)")
    p.add_argument("--in-process", action="store_true", help="no child process (debugging; default on CPU)")
    p.add_argument("--isolate", action="store_true", help="a child process also on CPU (testing the driver)")
    p.add_argument("--warmup-ms", type=float, default=25.0)
    p.add_argument("--rep-ms", type=float, default=100.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="CPU: torch threads (default 1 with --tiny)")
    p.add_argument("--cpu-triton", choices=("first", "all", "none"), default="first",
                   help="CPU with --tiny: scenes the Triton interpreter runs (default: the first only; it is slow)")
    p.add_argument("--measures", default=None, type=_measure_list,
                   help=f"comma list: run only these measures (among {', '.join(MEASURES)})")
    p.add_argument("--dtypes", default=list(DTYPES), type=_dtype_list,
                   help="comma list among bf16, fp32 (default both)")
    p.add_argument("--scenes", default=None, type=_scene_list,
                   help="comma list of AGENTSxPOLYLINES, e.g. 64x4096,512x1024 (instead of the quick / full lists)")
    p.add_argument("--batch", default=1, type=int, help="scenes per call (default 1; the paper trains 3 per GPU)")
    p.add_argument("--backends", default=list(BACKENDS), type=_backend_list,
                   help="comma list among triton, reference (default both; speedups need both)")
    # internal: the child process
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--events", default=None, help=argparse.SUPPRESS)
    p.add_argument("--start", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--emit-meta", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.device is None:
        try:
            import torch

            args.device = "cuda" if torch.cuda.is_available() else "cpu"
        except Exception:  # noqa: BLE001
            args.device = "cpu"
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker:
        return worker_main(args)
    rows = run(args.out, args.quick, device=args.device, tiny=args.tiny, budget_s=args.budget_s,
               item_timeout_s=args.item_timeout_s, isolate=False if args.in_process else (True if args.isolate else None),
               warmup_ms=args.warmup_ms, rep_ms=args.rep_ms, seed=args.seed, threads=args.threads,
               cpu_triton=args.cpu_triton, measures=args.measures, dtypes=args.dtypes, scenes=args.scenes,
               batch=args.batch, backends=args.backends)
    bad = [r for r in rows if r["status"] in ("error", "crashed", "timeout", "mismatch")]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
