"""Shared test utilities: an independent float64 loop oracle of KNARPE, random scene makers,
seeds, ``rel_err`` and ``poison``.

The oracle follows docs (the contract, sections 2-4) with explicit Python loops over tokens,
neighbours, heads and channels, and math.cos/math.sin; it never calls knarpe_kernels. It is
deliberately slow: keep shapes tiny (B, M, N <= ~12, D <= 32, k <= 7).

Seeds: every test draws a fresh seed from os.urandom (``fresh_seed``) and puts it in its
assertion messages; set KNARPE_TEST_SEED=<int> to replay one.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

XY_THETA = 1000.0
PARAM_NAMES = ("in_proj_weight", "in_proj_bias", "out_proj_weight", "out_proj_bias", "mlp_rpe.weight",
               "mlp_rpe.bias")


# --------------------------------------------------------------------------------------------
# seeds and comparisons
# --------------------------------------------------------------------------------------------
def reference_file(name: str) -> Path:
    """A file of the project's reference facts (``shared/reference``: the published state-dict
    listing). Looked up in $KNARPE_REFERENCE_DIR, then the ``shared`` folder beside the
    checkout, /work/shared (beside the main checkout, for clones elsewhere), then one inside the
    checkout. The GPU machine gets none of them: the planned gpu_check command carries a copy and
    sets the variable (docs/perf-notes.md, "Next")."""
    repo = Path(__file__).resolve().parents[1]
    dirs = [os.environ.get("KNARPE_REFERENCE_DIR"), repo.parent / "shared" / "reference", "/work/shared/reference",
            repo / "shared" / "reference"]
    for d in filter(None, dirs):
        if (Path(d) / name).is_file():
            return Path(d) / name
    raise FileNotFoundError(f"{name}: not in any of {[str(d) for d in dirs if d]}; set KNARPE_REFERENCE_DIR to the "
                            "folder holding the reference facts (shared/reference)")


def fresh_seed() -> int:
    """A new random seed (or KNARPE_TEST_SEED when set, to replay a failure)."""
    env = os.environ.get("KNARPE_TEST_SEED")
    if env:
        return int(env)
    return int.from_bytes(os.urandom(6), "little")


def generator(seed: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def rel_err(a: Tensor, b: Tensor) -> float:
    """||a - b|| / ||b|| in float64. NaN/inf anywhere never passes (returns inf, unless a and b
    hold the same non-finite values in the same places). If b == 0: 0.0 when a == 0 too, else inf.
    Shapes must match exactly."""
    a = torch.as_tensor(a).detach().cpu()
    b = torch.as_tensor(b).detach().cpu()
    if tuple(a.shape) != tuple(b.shape):
        raise AssertionError(f"shape mismatch: {tuple(a.shape)} vs {tuple(b.shape)}")
    if a.numel() == 0:
        return 0.0
    a = a.to(torch.float64)
    b = b.to(torch.float64)
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        return math.inf
    nb = torch.linalg.vector_norm(b).item()
    nd = torch.linalg.vector_norm(a - b).item()
    if nb == 0.0:
        return 0.0 if nd == 0.0 else math.inf
    return nd / nb


def assert_close_rel(actual: Tensor, expected: Tensor, tol: float, msg: str = "") -> None:
    e = rel_err(actual, expected)
    assert e <= tol, f"rel err {e:.3e} > {tol:.1e}. {msg}"


def assert_layer_output(out: Tensor, expect: Tensor, dtype: torch.dtype, shape, tol: float, masked: Tensor,
                        q_invalid: Optional[Tensor], msg: str) -> None:
    """A layer's output against the reference's: its dtype and shape, rel err <= ``tol``, and
    exactly 0 for every query with no neighbour (all of ``masked`` [B, M, k]) or padding
    (``q_invalid``)."""
    assert out.dtype == dtype and out.shape == shape, msg
    err = rel_err(out, expect)
    assert err <= tol, f"{msg} rel err {err:.2e} > {tol:.0e}"
    empty = masked.all(-1)
    if q_invalid is not None:
        empty = empty | q_invalid
    assert torch.all(out[empty] == 0), f"{msg} queries with no neighbour must give exactly 0"


def poison(x: Tensor, where: Optional[Tensor] = None, value: float = math.nan) -> Tensor:
    """A copy of ``x`` with the entries selected by ``where`` set to ``value`` (NaN by default).

    ``where`` is a bool tensor over x's leading dims (e.g. kv_invalid [B, N] for kv [B, N, D]
    or kv_pose [B, N, 3]); None poisons everything (e.g. a preallocated output buffer).
    Integer tensors get ``value`` clamped into their range (NaN -> a large positive number).
    """
    out = x.detach().clone()
    if not out.is_floating_point():
        info = torch.iinfo(out.dtype)
        value = info.max if (value != value or value > info.max) else max(int(value), info.min)
    if where is None:
        out.fill_(value)
        return out
    where = where.to(torch.bool)
    if where.shape != out.shape[: where.dim()]:
        raise ValueError(f"where {tuple(where.shape)} must match the leading dims of x {tuple(out.shape)}")
    out[where] = value
    return out


# --------------------------------------------------------------------------------------------
# random scenes and parameters
# --------------------------------------------------------------------------------------------
def random_poses(gen: torch.Generator, B: int, n: int, spread: float = 10.0, dtype=torch.float64) -> Tensor:
    """Continuous random poses (no ties in distances with probability 1): xy in
    [-spread, spread]^2, yaw in [-pi, pi) plus occasional multiples of 2 pi (the encoding is
    periodic and yaw is never wrapped)."""
    xy = (torch.rand(B, n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * spread
    yaw = (torch.rand(B, n, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    yaw = yaw + 2 * math.pi * torch.randint(-1, 2, (B, n, 1), generator=gen).to(torch.float64)
    return torch.cat([xy, yaw], dim=-1).to(dtype)


def random_mask(gen: torch.Generator, shape: Sequence[int], frac: float) -> Tensor:
    return torch.rand(*shape, generator=gen) < frac


def make_scene(seed: int, B: int = 2, M: int = 4, N: int = 6, D: int = 16, G: Optional[int] = None,
               dtype=torch.float64, pose_dtype=None, kv_invalid_frac: float = 0.0,
               q_invalid_frac: float = 0.0, spread: float = 10.0, device="cpu") -> Dict[str, Optional[Tensor]]:
    """q [B, M, D] (G None) or [B, M, G, D], kv [B, N, D], poses, masks (None when frac == 0),
    drawn on the CPU (the same values for every ``device``) and moved to ``device``."""
    gen = generator(seed)
    pose_dtype = pose_dtype or (torch.float64 if dtype == torch.float64 else torch.float32)
    q_shape = (B, M, D) if G is None else (B, M, G, D)
    scene = {
        "q": torch.randn(*q_shape, generator=gen, dtype=torch.float64).to(dtype),
        "kv": torch.randn(B, N, D, generator=gen, dtype=torch.float64).to(dtype),
        "q_pose": random_poses(gen, B, M, spread, pose_dtype),
        "kv_pose": random_poses(gen, B, N, spread, pose_dtype),
        "kv_invalid": random_mask(gen, (B, N), kv_invalid_frac) if kv_invalid_frac > 0 else None,
        "q_invalid": random_mask(gen, (B, M), q_invalid_frac) if q_invalid_frac > 0 else None,
    }
    return {n: (t.to(device) if t is not None else t) for n, t in scene.items()}


def make_params(seed: int, D: int, d_rpe: Optional[int] = None, bias: bool = True,
                dtype=torch.float64, scale: float = 1.0) -> Dict[str, Optional[Tensor]]:
    """Random weights with the published names (biases None when bias=False). Scaled like a
    trained layer (about 1/sqrt(fan_in)) so softmaxes are neither flat nor one-hot."""
    d_rpe = D if d_rpe is None else d_rpe
    gen = generator(seed ^ 0x5EED)

    def w(*shape):
        fan_in = shape[-1]
        return (torch.randn(*shape, generator=gen, dtype=torch.float64) * scale / math.sqrt(fan_in)).to(dtype)

    def b(n):
        return (torch.randn(n, generator=gen, dtype=torch.float64) * 0.5 * scale).to(dtype) if bias else None

    return {
        "in_proj_weight": w(3 * D, D), "in_proj_bias": b(3 * D),
        "out_proj_weight": w(D, D), "out_proj_bias": b(D),
        "mlp_rpe.weight": w(2 * D, d_rpe), "mlp_rpe.bias": b(2 * D),
    }


def functional_weights(params: Dict[str, Optional[Tensor]]) -> Dict[str, Optional[Tensor]]:
    """The keyword arguments of knarpe_kernels.knarpe_attention for a params dict."""
    return {
        "in_proj_weight": params["in_proj_weight"], "in_proj_bias": params["in_proj_bias"],
        "out_proj_weight": params["out_proj_weight"], "out_proj_bias": params["out_proj_bias"],
        "rpe_weight": params["mlp_rpe.weight"], "rpe_bias": params["mlp_rpe.bias"],
    }


def load_params(module, params: Dict[str, Optional[Tensor]]):
    """Copy a params dict into a KnarpeAttention (strict: names and shapes must match)."""
    state = {k: v for k, v in params.items() if v is not None}
    module.load_state_dict(state, strict=True)
    return module


def reference_and_fast(seed: int, D: int, H: int, d_rpe: Optional[int], bias: bool, dtype: torch.dtype,
                       device="cpu"):
    """(float64 reference-backend module, triton-backend module in ``dtype``) with the same random
    weights; the reference gets exactly the weights the kernel sees (rounded to ``dtype``)."""
    import knarpe_kernels as kk

    params = make_params(seed, D, d_rpe=d_rpe, bias=bias, dtype=torch.float64)
    ref = load_params(kk.KnarpeAttention(D, H, d_rpe=d_rpe, bias=bias, backend="reference").double(), params)
    fast = kk.KnarpeAttention(D, H, d_rpe=d_rpe, bias=bias, backend="triton").to(dtype)
    fast.load_state_dict(ref.state_dict())
    ref.load_state_dict({n: t.to(dtype).double() for n, t in fast.state_dict().items()})
    return ref.to(device), fast.to(device)


def far_rows_case(gen: torch.Generator, N: int, M: int, k: int, width: int, dtype: torch.dtype, device="cpu",
                  tail: int = 4096, batch: int = 1) -> Dict[str, Tensor]:
    """A selection into the far end of a big key buffer, for index-arithmetic checks.

    ``batch`` elements of N keys; only the last one has neighbours (so its rows start
    (batch - 1) * N rows in). Each of its M queries picks k distinct rows among the last ``tail``
    of N (its first two slots among the first 1000 instead), ~20% of slots masked; every slot of
    the other elements is masked. ``kv_proj`` [batch, N, width] (``dtype``) is NaN except on the
    picked rows, ``kv_pose`` [batch, N, 3] zero except there, ``kv_invalid`` [batch, N] True
    except there (for the one-launch selection, which must find them itself). The last element's
    picked rows alone, in index order, are ``kv_small`` / ``pose_small`` (batch 1) with the
    selection remapped to ``idx_small`` and the queries ``q_pose_small`` / ``masked_small``: a
    correct kernel gives the same result on both. ``uniq`` [n_small] lists the picked rows (on
    ``device``, as are all tensors).
    """
    tail = min(N, tail)
    idx = torch.zeros(batch, M, k, dtype=torch.int64)
    idx[-1] = (N - 1 - torch.randperm(tail, generator=gen)[: M * k]).view(M, k)
    idx[-1, :, :2] = torch.randint(0, min(N, 1000), (M, 2), generator=gen)
    masked = torch.ones(batch, M, k, dtype=torch.bool)
    masked[-1] = torch.rand(M, k, generator=gen) < 0.2
    uniq, idx_small = torch.unique(idx[-1], return_inverse=True)
    kv_small = torch.randn(1, uniq.numel(), width, generator=gen).to(dtype)
    pose_small = torch.randn(1, uniq.numel(), 3, generator=gen) * 5.0
    q_pose = torch.randn(batch, M, 3, generator=gen) * 5.0
    case = dict(idx=idx, masked=masked, uniq=uniq, idx_small=idx_small.view(1, M, k), kv_small=kv_small,
                pose_small=pose_small, q_pose=q_pose, q_pose_small=q_pose[-1:].clone(),
                masked_small=masked[-1:].clone())
    case = {name: t.to(device) for name, t in case.items()}
    case["kv_proj"] = torch.full((batch, N, width), float("nan"), dtype=dtype, device=device)
    case["kv_proj"][-1, case["uniq"]] = case["kv_small"][0]
    case["kv_pose"] = torch.zeros(batch, N, 3, device=device)
    case["kv_pose"][-1, case["uniq"]] = case["pose_small"][0]
    case["kv_invalid"] = torch.ones(batch, N, dtype=torch.bool, device=device)
    case["kv_invalid"][-1, case["uniq"]] = False
    return case


# --------------------------------------------------------------------------------------------
# the oracle: plain Python floats, explicit loops
# --------------------------------------------------------------------------------------------
def xy_freqs_published(d_rpe: int) -> List[float]:
    """The d_rpe/8 frequencies of PE(x), exactly as the published checkpoints store them:
    1 / 1000 ** (arange(0, n, 2) / n) evaluated in float32 (n = d_rpe / 4)."""
    n = d_rpe // 4
    f = 1.0 / (XY_THETA ** (torch.arange(0, n, 2)[: n // 2].to(torch.float32) / n))
    assert f.dtype == torch.float32
    return [float(v) for v in f.tolist()]


def yaw_freqs(d_rpe: int) -> List[float]:
    return [float(t + 1) for t in range(d_rpe // 4)]


def oracle_rel_pose(qp: Sequence[float], kp: Sequence[float]) -> Tuple[float, float, float]:
    """Pose of key kp = (x, y, yaw) in the frame of query qp (contract section 2)."""
    dx, dy = kp[0] - qp[0], kp[1] - qp[1]
    c, s = math.cos(qp[2]), math.sin(qp[2])
    return (c * dx + s * dy, -s * dx + c * dy, kp[2] - qp[2])


def oracle_encoding(rel: Sequence[float], d_rpe: int) -> List[float]:
    """RPE = [PE(x), PE(y), AE(yaw)], each [cos half, sin half]."""
    f_xy, f_yaw = xy_freqs_published(d_rpe), yaw_freqs(d_rpe)
    out: List[float] = []
    for value, freqs in ((rel[0], f_xy), (rel[1], f_xy), (rel[2], f_yaw)):
        out += [math.cos(f * value) for f in freqs]
        out += [math.sin(f * value) for f in freqs]
    assert len(out) == d_rpe
    return out


def _pose_finite(p: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in p)


def oracle_knn(q_pose: Tensor, kv_pose: Tensor, k: int, kv_invalid: Optional[Tensor] = None,
               dist_limit: Union[None, float, Tensor] = None) -> List[List[List[Tuple[int, bool]]]]:
    """sel[b][m] = list of (j, masked) for the (up to k) nearest valid keys, ascending distance,
    lower index first on ties. Keys with a non-finite distance are never selected. Masked means
    farther than dist_limit. Only real slots are listed (len <= k)."""
    qp_all, kp_all = q_pose.tolist(), kv_pose.tolist()
    inv = kv_invalid.tolist() if kv_invalid is not None else None
    lim = dist_limit.tolist() if isinstance(dist_limit, Tensor) else dist_limit
    B, M, N = q_pose.shape[0], q_pose.shape[1], kv_pose.shape[1]
    sel = []
    for b in range(B):
        rows = []
        for m in range(M):
            qp = qp_all[b][m]
            cand = []
            for j in range(N):
                if inv is not None and inv[b][j]:
                    continue
                kp = kp_all[b][j]
                d = math.sqrt((kp[0] - qp[0]) ** 2 + (kp[1] - qp[1]) ** 2)
                if math.isfinite(d):
                    cand.append((d, j))
            cand.sort()  # by distance, then index: ties go to the lower index
            limit = None if lim is None else (lim if not isinstance(lim, list) else lim[b][m])
            rows.append([(j, limit is not None and d > limit) for d, j in cand[:k]])
        sel.append(rows)
    return sel


def _matvec(W: List[List[float]], x: Sequence[float], bias: Optional[List[float]], rows: range) -> List[float]:
    out = []
    for r in rows:
        acc = bias[r] if bias is not None else 0.0
        for c, xc in enumerate(x):
            acc += W[r][c] * xc
        out.append(acc)
    return out


def oracle_attention(q: Tensor, kv: Tensor, q_pose: Tensor, kv_pose: Tensor, k: int,
                     params: Dict[str, Optional[Tensor]], n_head: int, kv_invalid: Optional[Tensor] = None,
                     q_invalid: Optional[Tensor] = None, dist_limit: Union[None, float, Tensor] = None,
                     selection=None) -> Tensor:
    """KNARPE attention (contract section 4) in float64 with Python loops. Returns q's shape,
    float64. ``selection`` (as oracle_knn returns) overrides the neighbour search."""
    squeeze = q.dim() == 3
    qf = (q[:, :, None] if squeeze else q).to(torch.float64).tolist()
    kvf = kv.to(torch.float64).tolist()
    qp_all = q_pose.to(torch.float64).tolist()
    kp_all = kv_pose.to(torch.float64).tolist()
    B, M = len(qf), q.shape[1]
    G = 1 if squeeze else q.shape[2]
    D = q.shape[-1]
    H, dh = n_head, D // n_head
    P = {name: (None if t is None else t.to(torch.float64).tolist()) for name, t in params.items()}
    W_in, b_in = P["in_proj_weight"], P["in_proj_bias"]
    W_out, b_out = P["out_proj_weight"], P["out_proj_bias"]
    W_rpe, b_rpe = P["mlp_rpe.weight"], P["mlp_rpe.bias"]
    d_rpe = len(W_rpe[0])
    qinv = q_invalid.tolist() if q_invalid is not None else None
    if selection is None:
        selection = oracle_knn(q_pose.to(torch.float64), kv_pose.to(torch.float64), k, kv_invalid,
                               dist_limit.to(torch.float64) if isinstance(dist_limit, Tensor) else dist_limit)
    scale = 1.0 / math.sqrt(dh)
    out = [[[[0.0] * D for _ in range(G)] for _ in range(M)] for _ in range(B)]
    for b in range(B):
        for m in range(M):
            if qinv is not None and qinv[b][m]:
                continue
            nbrs = [j for j, is_masked in selection[b][m] if not is_masked]
            if not nbrs:
                continue
            keys, values = [], []
            for j in nbrs:
                u = kvf[b][j]
                rho = oracle_encoding(oracle_rel_pose(qp_all[b][m], kp_all[b][j]), d_rpe)
                k_j = _matvec(W_in, u, b_in, range(D, 2 * D))
                v_j = _matvec(W_in, u, b_in, range(2 * D, 3 * D))
                rk = _matvec(W_rpe, rho, b_rpe, range(0, D))
                rv = _matvec(W_rpe, rho, b_rpe, range(D, 2 * D))
                keys.append([a + c for a, c in zip(k_j, rk)])
                values.append([a + c for a, c in zip(v_j, rv)])
            for g in range(G):
                q_i = _matvec(W_in, qf[b][m][g], b_in, range(0, D))
                z = [0.0] * D
                for h in range(H):
                    cols = range(h * dh, (h + 1) * dh)
                    e = [sum(q_i[c] * key[c] for c in cols) * scale for key in keys]
                    mx = max(e)
                    w = [math.exp(x - mx) for x in e]
                    s = sum(w)
                    for c in cols:
                        z[c] = sum(wi / s * val[c] for wi, val in zip(w, values))
                out[b][m][g] = _matvec(W_out, z, b_out, range(D))
    res = torch.tensor(out, dtype=torch.float64).reshape(B, M, G, D)
    return res[:, :, 0] if squeeze else res


def selection_to_sets(sel) -> List[List[frozenset]]:
    """The unmasked neighbour set of each query, from an oracle selection."""
    return [[frozenset(j for j, mk in row if not mk) for row in rows] for rows in sel]


def knn_to_sets(idx: Tensor, masked: Tensor) -> List[List[frozenset]]:
    """The unmasked neighbour set of each query, from knn_select's (idx, masked)."""
    out = []
    for ib, mb in zip(idx.tolist(), masked.tolist()):
        out.append([frozenset(j for j, mk in zip(ir, mr) if not mk) for ir, mr in zip(ib, mb)])
    return out


def recorded_ops():
    """A TorchDispatchMode whose ``names`` list gets the name of every aten op run under it
    (``"addmm"``, ``"relu"``, ...): ``with recorded_ops() as ops: ...; assert "add" not in ops.names``."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class RecordedOps(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.names: List[str] = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.names.append(func.__name__.split(".")[0])
            return func(*args, **(kwargs or {}))

    return RecordedOps()
