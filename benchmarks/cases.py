"""Benchmark shapes, synthetic scenes and the work model (bytes, sin/cos, FLOPs) of each case.

Shapes are the HPTR paper's (D = 256, 4 heads, d_rpe = 256, WOMD setting; contract section 6)
plus two larger ones and two scaling series (map tokens, agents) for the plots.

Scenes: map tokens spread over a box (half uniform, half clustered around "intersections"),
traffic lights and agents placed near map tokens, yaws uniform in [-pi, pi), a tail of 5-10 %
padding per token kind (kv_invalid, and q_invalid for queries that are padding tokens), fresh
random features (never zeros), random non-zero biases. Positions are continuous random
numbers, so distance ties have probability ~0 (the KNN checks still tell ties from errors).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Dict, List, Optional

import torch

# --------------------------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------------------------
# q_kind: which tokens the queries are
#   "self"      the kv tokens themselves (self-attention among map tokens), M = N
#   "tl"        traffic-light stop points, not among the keys, placed near map tokens
#   "agent"     agents, not among the keys, placed near map tokens
#   "kv-agent"  the agent tokens at the end of kv (anchor-to-all: G anchors per agent)


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    B: int
    M: int
    N: int
    k: int
    G: int = 1
    D: int = 256
    H: int = 4
    d_rpe: int = 256
    q_kind: str = "self"
    n_map: int = 0  # kv = [map tokens, traffic lights, agents]
    n_tl: int = 0
    n_agent: int = 0
    headline: bool = True  # paper / table case (False: only a point of a scaling series)
    series: Optional[str] = None  # "map" (self-attention, k=36) or "agents" (anchors, k=360)
    quick: bool = True  # part of --quick

    def __post_init__(self):
        if self.n_map + self.n_tl + self.n_agent != self.N:
            raise ValueError(f"{self.name}: n_map + n_tl + n_agent != N")
        if self.q_kind == "self" and self.M != self.N:
            raise ValueError(f"{self.name}: self-attention needs M == N")
        if self.q_kind == "kv-agent" and self.M != self.n_agent:
            raise ValueError(f"{self.name}: kv-agent queries need M == n_agent")
        if self.D % self.H:
            raise ValueError(f"{self.name}: D % H != 0")

    @property
    def d_head(self) -> int:
        return self.D // self.H

    @property
    def label(self) -> str:
        return f"{self.name}"

    def shape_str(self) -> str:
        g = f"x{self.G}" if self.G > 1 else ""
        return f"B={self.B} {self.M}{g}->{self.N} k={self.k}"

    def with_batch(self, B: int) -> "Case":
        if B == self.B:
            return self
        name = self.name.replace(f" B={self.B}", "")
        return dataclasses.replace(self, name=f"{name} B={B}", B=B)

    def as_dict(self) -> Dict:
        d = dataclasses.asdict(self)
        d["d_head"] = self.d_head
        return d


def _map(name, B, T, k=36, **kw):
    return Case(name, B, T, T, k, 1, q_kind="self", n_map=T, **kw)


def _anchors(name, B, A, n_map=1024, n_tl=40, k=360, G=6, **kw):
    return Case(name, B, A, n_map + n_tl + A, k, G, q_kind="kv-agent", n_map=n_map, n_tl=n_tl, n_agent=A, **kw)


CASES: List[Case] = [
    _map("intra-map B=1", 1, 1024, series="map"),
    _map("intra-map B=3", 3, 1024),
    Case("enhance-TL", 1, 40, 1024, 72, 1, q_kind="tl", n_map=1024),
    Case("enhance-agent", 1, 64, 1064, 144, 1, q_kind="agent", n_map=1024, n_tl=40),
    _anchors("anchor-to-all B=1", 1, 64, series="agents"),
    _anchors("anchor-to-all B=3", 3, 64),
    _map("big map", 1, 16384, series="map"),
    _anchors("many agents", 1, 512, n_tl=64, series="agents"),  # 512 x 6 -> 1024 + 64 + 512 = 1600
]

# extra points of the scaling series (plots: time and memory vs number of queries)
SERIES_CASES: List[Case] = [
    _map("map 512", 1, 512, series="map", headline=False),
    _map("map 2048", 1, 2048, series="map", headline=False),
    _map("map 4096", 1, 4096, series="map", headline=False),  # also in the published timings
    _map("map 8192", 1, 8192, series="map", headline=False, quick=False),
    _anchors("agents 128", 1, 128, series="agents", headline=False),
    _anchors("agents 256", 1, 256, series="agents", headline=False),  # 256 x 6 -> 1320: published
]

# KNN alone: (tokens T, k) with queries = keys = T map tokens, plus every case's own shape
KNN_GRID = [(1128, 36), (1128, 360), (65536, 36), (65536, 360)]


def tiny(case: Case, D: int = 32, H: int = 2, d_rpe: int = 32) -> Case:
    """A CPU-sized version of a case (same structure: kind of queries, G, relative k)."""
    def s(n, div, lo):
        return max(lo, n // div) if n else 0

    n_map, n_tl, n_agent = s(case.n_map, 16, 24), s(case.n_tl, 8, 3), s(case.n_agent, 16, 4)
    N = n_map + n_tl + n_agent
    if case.q_kind == "self":
        M = N
    elif case.q_kind == "kv-agent":
        M = n_agent
    elif case.q_kind == "tl":
        M = s(case.M, 8, 5)
    else:
        M = s(case.M, 16, 4)
    k = max(3, min(case.k // 6, N - 2)) + 1  # odd-ish, not a power of two, < N
    return dataclasses.replace(case, M=M, N=N, k=k, D=D, H=H, d_rpe=d_rpe, n_map=n_map, n_tl=n_tl,
                               n_agent=n_agent)


def tiny_knn_grid():
    return [(96, 9), (96, 40), (257, 9)]


def select_cases(quick: bool, device: str, include_series: bool = True) -> List[Case]:
    cases = [c for c in CASES + (SERIES_CASES if include_series else []) if c.quick or not quick]
    if device == "cpu":
        seen, out = set(), []
        for c in cases:
            t = tiny(c)
            if t.name not in seen:
                seen.add(t.name)
                out.append(t)
        return out
    return cases


def case_family(case: Case) -> str:
    """A case's name without its batch suffix: "anchor-to-all B=3" -> "anchor-to-all"."""
    head, _, tail = case.name.rpartition(" B=")
    return head if head and tail.isdigit() else case.name


def pick_cases(cases: List[Case], spec: str):
    """(the cases a --cases comma list names, in ``cases``' order; the names that matched none). A
    name is a case's own ("anchor-to-all B=3") or its family's ("anchor-to-all": every batch size),
    so one list serves the forward phase's B = 1 and B = 3 cases and the backward's B = 3 ones."""
    names = [n.strip() for n in spec.split(",") if n.strip()]
    picked = [c for c in cases if c.name in names or case_family(c) in names]
    unmatched = [n for n in names if not any(n in (c.name, case_family(c)) for c in cases)]
    return picked, unmatched


def find_case(name: str) -> Case:
    for c in CASES + SERIES_CASES:
        if c.name == name:
            return c
    raise KeyError(name)


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------
def _gen(device, seed: int) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed(int(seed))
    return g


def map_positions(n: int, B: int, g: torch.Generator, device, side: float) -> torch.Tensor:
    """[B, n, 2]: half uniform in a side x side box centred on 0, half in gaussian clusters
    (intersections, sigma 4-12 m) around random centres."""
    if n == 0:
        return torch.zeros(B, 0, 2, device=device)
    uni = (torch.rand(B, n, 2, generator=g, device=device) - 0.5) * side
    n_clusters = max(1, n // 48)
    centres = (torch.rand(B, n_clusters, 2, generator=g, device=device) - 0.5) * side * 0.8
    which = torch.randint(0, n_clusters, (B, n), generator=g, device=device)
    sigma = 4.0 + 8.0 * torch.rand(B, n, 1, generator=g, device=device)
    clu = torch.gather(centres, 1, which[..., None].expand(B, n, 2)) + sigma * torch.randn(
        B, n, 2, generator=g, device=device)
    pick = torch.rand(B, n, 1, generator=g, device=device) < 0.5
    return torch.where(pick, clu, uni)


def near(anchor_xy: torch.Tensor, n: int, sigma: float, g: torch.Generator) -> torch.Tensor:
    """[B, n, 2] points near random points of anchor_xy [B, A, 2] (gaussian offsets)."""
    B, A, _ = anchor_xy.shape
    which = torch.randint(0, A, (B, n), generator=g, device=anchor_xy.device)
    base = torch.gather(anchor_xy, 1, which[..., None].expand(B, n, 2))
    return base + sigma * torch.randn(B, n, 2, generator=g, device=anchor_xy.device)


def tail_padding(B: int, n: int, g: torch.Generator, device, lo: float = 0.05, hi: float = 0.10) -> torch.Tensor:
    """[B, n] bool: the last 5-10 % of the tokens of each scene are padding (True)."""
    if n == 0:
        return torch.zeros(B, 0, dtype=torch.bool, device=device)
    frac = lo + (hi - lo) * torch.rand(B, 1, generator=g, device=device)
    n_pad = torch.clamp((frac * n).round().long(), 1 if n >= 10 else 0, n - 1)
    pos = torch.arange(n, device=device)[None, :]
    return pos >= (n - n_pad)


def with_yaw(xy: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    yaw = (torch.rand(*xy.shape[:-1], 1, generator=g, device=xy.device) * 2 - 1) * math.pi
    return torch.cat([xy, yaw], dim=-1)


def make_scene(case: Case, device="cpu", seed: int = 0, dtype=torch.float32, B: Optional[int] = None,
               padding: bool = True) -> Dict[str, Optional[torch.Tensor]]:
    """Inputs of one call: q [B, M, D] or [B, M, G, D], kv [B, N, D], q_pose, kv_pose (fp32),
    kv_invalid [B, N], q_invalid [B, M] (None without padding). Features are in ``dtype``."""
    B = case.B if B is None else B
    g = _gen(device, seed)
    side = 200.0 * math.sqrt(max(case.n_map, 1) / 1024.0)  # keep the density of a WOMD scene
    map_xy = map_positions(case.n_map, B, g, device, side)
    anchor = map_xy if case.n_map else (torch.rand(B, 16, 2, generator=g, device=device) - 0.5) * side
    tl_xy = near(anchor, case.n_tl, 1.0, g)
    ag_xy = near(anchor, case.n_agent, 2.0, g)
    kv_pose = with_yaw(torch.cat([map_xy, tl_xy, ag_xy], dim=1), g).contiguous()
    inv = [tail_padding(B, n, g, device) if padding else torch.zeros(B, n, dtype=torch.bool, device=device)
           for n in (case.n_map, case.n_tl, case.n_agent)]
    kv_invalid = torch.cat(inv, dim=1)
    kv = torch.randn(B, case.N, case.D, generator=g, device=device).to(dtype)
    if case.q_kind == "self":
        q_pose, q_invalid = kv_pose, kv_invalid
        q = kv if case.G == 1 else torch.randn(B, case.M, case.G, case.D, generator=g, device=device).to(dtype)
    elif case.q_kind == "kv-agent":
        lo = case.n_map + case.n_tl
        q_pose, q_invalid = kv_pose[:, lo:].contiguous(), kv_invalid[:, lo:].contiguous()
        q = _q_features(case, B, g, device, dtype)
    else:
        sigma = 1.0 if case.q_kind == "tl" else 2.0
        q_pose = with_yaw(near(anchor, case.M, sigma, g), g).contiguous()
        q_invalid = (tail_padding(B, case.M, g, device) if padding
                     else torch.zeros(B, case.M, dtype=torch.bool, device=device))
        q = _q_features(case, B, g, device, dtype)
    scene = dict(q=q, kv=kv, q_pose=q_pose, kv_pose=kv_pose, kv_invalid=kv_invalid, q_invalid=q_invalid)
    if not padding:
        scene["kv_invalid"] = scene["q_invalid"] = None
    return scene


def _q_features(case: Case, B: int, g, device, dtype) -> torch.Tensor:
    shape = (B, case.M, case.D) if case.G == 1 else (B, case.M, case.G, case.D)
    return torch.randn(*shape, generator=g, device=device).to(dtype)


def scene_to(scene: Dict, dtype=None, pose_dtype=None) -> Dict:
    """A copy of a scene with features cast to ``dtype`` and poses to ``pose_dtype``."""
    out = {}
    for key, t in scene.items():
        if t is None or t.dtype == torch.bool:
            out[key] = t
        elif key.endswith("pose"):
            out[key] = t.to(pose_dtype) if pose_dtype is not None else t
        else:
            out[key] = t.to(dtype) if dtype is not None else t
    if scene.get("q") is scene.get("kv"):  # keep self-attention's q is kv
        out["q"] = out["kv"]
    return out


def scene_bytes(scene: Dict) -> int:
    seen, total = set(), 0
    for t in scene.values():
        if isinstance(t, torch.Tensor) and id(t) not in seen:
            seen.add(id(t))
            total += t.numel() * t.element_size()
    return total


def make_module(case: Case, device="cpu", seed: int = 0, backend: str = "reference", bias: bool = True):
    """A KnarpeAttention with xavier weights and random non-zero biases (never zeros)."""
    from knarpe_kernels import KnarpeAttention

    torch.manual_seed(int(seed))
    m = KnarpeAttention(case.D, case.H, d_rpe=case.d_rpe, bias=bias, backend=backend)
    with torch.no_grad():
        for name, p in m.named_parameters():
            if name.endswith("bias"):
                p.normal_(0.0, 0.2)
    return m.to(device).eval()


def module_copy(module, dtype=None, backend: Optional[str] = None):
    m = copy.deepcopy(module)
    if dtype is not None:
        m = m.to(dtype)
    if backend is not None:
        m.backend = backend
    return m


# --------------------------------------------------------------------------------------------
# work model: what must move and be computed (contract section 5)
# --------------------------------------------------------------------------------------------
def work(case: Case, compute_bytes: int, in_bytes: int, B: Optional[int] = None) -> Dict[str, float]:
    """Counts for one forward call.

    compute_bytes: element size of the compute dtype (bf16 2, fp32 4); in_bytes: of the
    features the caller passes (fp32 under autocast). Returns:

    hbm_bytes      the fewest device-memory bytes: features in (q once, kv once; self-attention
                   reads one tensor), output, poses, masks, the selection written (idx int64 +
                   masked bool, what return_knn hands back), parameters
    design_bytes   hbm_bytes + what the fused design adds: kv_proj [B, N, 2D] written and read
                   once, q_scaled / qhat / z / sigma round trips
    l2_bytes       per-pair gathers: k and v rows of each neighbour (2D * dtype) and its pose
    sincos_min     sin+cos pairs per call with the AE rotation identity: PE(x), PE(y) per pair
                   (d_rpe/4), AE(theta_j) per key token (d_rpe/4), AE rotation per query
    sincos_naive   every channel of rho_ij per pair: d_rpe/2 sin+cos pairs
    flops          per pair 4 * G * H * (d_head + d_rpe) (logits q.k and qhat.rho, values a.v and
                   a.rho), plus the per-token GEMMs (q, kv, qhat, W^v sigma, out)
    """
    B = case.B if B is None else B
    M, N, k, G, D, H, R = case.M, case.N, case.k, case.G, case.D, case.H, case.d_rpe
    dh = D // H
    pairs = B * M * min(k, N)
    qg = B * M * G
    q_in = 0 if (case.q_kind == "self" and G == 1) else qg * D * in_bytes
    params = (3 * D * D + D * D + 2 * D * R + 6 * D) * in_bytes
    hbm = (q_in + B * N * D * in_bytes + qg * D * compute_bytes + B * (M + N) * 3 * 4 + B * (M + N)
           + B * M * k * 9 + params)
    design = (hbm + 2 * B * N * 2 * D * compute_bytes
              + 2 * qg * D * compute_bytes + 2 * qg * H * R * compute_bytes  # q_scaled, qhat
              + 2 * qg * D * 4 + 2 * qg * H * R * 4)  # z, sigma (fp32)
    l2 = pairs * (2 * D * compute_bytes + 12 + 9)
    sincos_min = pairs * (R // 4) + B * N * (R // 4) + B * M * (R // 4)
    sincos_naive = pairs * (R // 2)
    flops_pairs = pairs * 4 * G * H * (dh + R)
    flops_tokens = 2 * qg * D * D + 2 * B * N * D * 2 * D + 2 * (2 * qg * D * R) + 2 * qg * D * D
    return dict(pairs=pairs, hbm_bytes=hbm, design_bytes=design, l2_bytes=l2, sincos_min=sincos_min,
                sincos_naive=sincos_naive, flops_pairs=flops_pairs, flops_tokens=flops_tokens,
                flops=flops_pairs + flops_tokens)


def floor_ms(w: Dict[str, float], ceil: Dict[str, Optional[float]], mm_key: str) -> Dict[str, Optional[float]]:
    """Floor time = max over the terms (bytes / bandwidth, sin-cos / rate, FLOPs / matmul rate).

    ceil: measured ceilings (GB/s, G sincos/s, TFLOP/s); mm_key picks the matmul rate
    ("bf16_tflops", "fp32_tflops", "tf32_tflops"). Missing ceilings give None terms.
    """
    def term(num, rate, scale):
        if not rate or rate <= 0:
            return None
        return num / (rate * scale) * 1e3

    terms = {
        "hbm": term(w["hbm_bytes"], ceil.get("copy_gbs"), 1e9),
        "l2": term(w["l2_bytes"], ceil.get("l2_read_gbs"), 1e9),
        "sincos": term(w["sincos_min"], ceil.get("sincos_gps"), 1e9),
        "flops": term(w["flops"], ceil.get(mm_key), 1e12),
    }
    known = {k: v for k, v in terms.items() if v is not None}
    out = {f"floor_{k}_ms": v for k, v in terms.items()}
    out["floor_sincos_naive_ms"] = term(w["sincos_naive"], ceil.get("sincos_gps"), 1e9)
    out["floor_ms"] = max(known.values()) if known else None
    out["floor_bound_by"] = max(known, key=known.get) if known else None
    return out
