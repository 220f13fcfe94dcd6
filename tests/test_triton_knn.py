"""Tests of the Triton exact-kNN kernel (knarpe_kernels/triton/knn.py).

By default the kernel runs through the Triton interpreter on CPU tensors
(TRITON_INTERPRET=1 is set here, before triton is imported, unless the
environment already sets it).  With TRITON_INTERPRET=0 and a CUDA device the
same tests run the compiled kernel on the GPU, plus a few large GPU-only
cases.  The oracle always runs in torch on the CPU.

Every randomised test draws a fresh seed (hash of the test id plus a random
draw) and prints it on failure; set KNN_TEST_SEED to replay one.
"""

import os

os.environ.setdefault("TRITON_INTERPRET", "1")

import random  # noqa: E402
import zlib  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

pytest.importorskip("triton")

if os.environ.get("TRITON_INTERPRET") == "1":
    DEVICE = "cpu"
elif torch.cuda.is_available():
    DEVICE = "cuda"
else:
    pytest.skip("needs TRITON_INTERPRET=1 or a CUDA device", allow_module_level=True)

cuda_only = pytest.mark.skipif(DEVICE != "cuda", reason="large case, compiled kernel on CUDA only")
pytestmark = [
    pytest.mark.filterwarnings("ignore:Conversion of an array with ndim > 0:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning"),
]

import knarpe_kernels as kk  # noqa: E402
from knarpe_kernels import graph_mode  # noqa: E402
from knarpe_kernels.triton import knn as knn_mod  # noqa: E402
from knarpe_kernels.triton.knn import knn_select_triton  # noqa: E402

INF = float("inf")
NAN = float("nan")


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
@pytest.fixture
def gen(request):
    """A torch.Generator with a fresh seed; the seed is reported on failure."""
    env = os.environ.get("KNN_TEST_SEED")
    if env is not None:
        seed = int(env)
    else:
        seed = (zlib.crc32(request.node.nodeid.encode()) + random.getrandbits(31)) % (2**63)
    print(f"knn test seed: {seed} (replay with KNN_TEST_SEED={seed})")
    g = torch.Generator().manual_seed(seed)
    return g


def oracle(q_pose, kv_pose, k, kv_invalid=None, dist_limit=None):
    """Dense reference: fp32 d2, invalid / non-finite -> inf, stable sort."""
    B, M, _ = q_pose.shape
    N = kv_pose.shape[1]
    q = q_pose.float()
    kv = kv_pose.float()
    dx = kv[:, None, :, 0] - q[:, :, None, 0]
    dy = kv[:, None, :, 1] - q[:, :, None, 1]
    d2 = dx * dx + dy * dy
    d2 = torch.where(torch.isfinite(d2), d2, torch.full_like(d2, INF))
    if kv_invalid is not None:
        d2 = d2.masked_fill(kv_invalid[:, None, :], INF)
    d2s, order = torch.sort(d2, dim=-1, stable=True)
    kk = min(k, N)
    idx = torch.zeros(B, M, k, dtype=torch.int64)
    masked = torch.ones(B, M, k, dtype=torch.bool)
    idx[..., :kk] = order[..., :kk]
    sel = d2s[..., :kk]
    m = ~torch.isfinite(sel)
    if dist_limit is not None:
        if isinstance(dist_limit, torch.Tensor):
            lim = dist_limit.float()
        else:
            lim = torch.full((B, M), float(dist_limit), dtype=torch.float32)
        lim2 = lim * lim.abs()
        m = m | (sel > lim2[..., None])
    masked[..., :kk] = m
    return idx, masked


def check(q, kv, k, inv=None, lim=None, seed=None):
    """Run kernel and oracle; assert exact agreement; return the outputs."""
    B, M, _ = q.shape
    N = kv.shape[1]
    dev = lambda t: t.to(DEVICE) if isinstance(t, torch.Tensor) else t  # noqa: E731
    idx, masked = knn_select_triton(dev(q), dev(kv), k, kv_invalid=dev(inv), dist_limit=dev(lim))
    assert idx.device.type == DEVICE and masked.device.type == DEVICE
    idx, masked = idx.cpu(), masked.cpu()
    tag = f"seed={seed} B={B} M={M} N={N} k={k}"
    assert idx.shape == (B, M, k) and idx.dtype == torch.int64, tag
    assert masked.shape == (B, M, k) and masked.dtype == torch.bool, tag
    # no garbage anywhere: every slot was written with an in-range index
    if N > 0 and idx.numel():
        assert int(idx.min()) >= 0 and int(idx.max()) < N, f"index out of range, {tag}"
    assert masked.view(torch.uint8).le(1).all(), f"garbage in masked, {tag}"
    ref_idx, ref_masked = oracle(q, kv, k, inv, lim)
    bad = masked != ref_masked
    assert not bad.any(), f"masked pattern differs at {bad.nonzero()[:5].tolist()}, {tag}"
    keep = ~ref_masked
    diff = (idx != ref_idx) & keep
    assert not diff.any(), (
        f"indices differ at {diff.nonzero()[:5].tolist()}: got {idx[diff][:5].tolist()} "
        f"want {ref_idx[diff][:5].tolist()}, {tag}")
    return idx, masked


def rand_pose(g, *shape, scale=10.0, dtype=torch.float32):
    return (torch.randn(*shape, 3, generator=g) * scale).to(dtype)


def rand_invalid(g, B, N, p=0.3):
    return torch.rand(B, N, generator=g) < p


# --------------------------------------------------------------------------
# random agreement with the oracle
# --------------------------------------------------------------------------
# (B, M, N, k, invalid, limit) -- limit in {None, "float", "tensor"}
CASES = [
    (1, 5, 37, 1, False, None),
    (3, 5, 37, 1, True, "tensor"),
    (1, 7, 50, 5, False, None),
    (3, 17, 129, 5, True, None),
    (3, 9, 300, 5, False, "float"),
    (1, 20, 300, 36, False, None),
    (3, 11, 129, 36, True, "float"),
    (1, 13, 77, 37, False, "tensor"),
    (3, 6, 300, 37, True, None),
    (1, 20, 300, 70, False, None),
    (3, 9, 211, 70, True, "tensor"),
    (2, 3, 45, 70, False, "float"),  # k > N
    (2, 4, 130, 300, True, None),  # KP = 512 path, k > N
    (1, 2, 70, 1024, False, "tensor"),  # KP = 1024 path, k > N
    (1, 3, 1030, 1000, True, None),  # KP = 1024, two key tiles
]


def _case_id(c):
    B, M, N, k, inv, lim = c
    return f"B{B}-M{M}-N{N}-k{k}-{'inv' if inv else 'noinv'}-lim_{lim}"


def _force_path(name, monkeypatch):
    """Put the launcher on one selection path: "whole-row" (one program per query row, all its
    keys as one tile; every case here has few enough keys), or the buffered or registers-only
    streaming helper (whole rows off). "whole-row-threshold": whole rows selected threshold first
    (KNN_THRESHOLD_ROWS)."""
    if name in ("whole-row", "whole-row-threshold"):
        monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_MAX_KEYS", 2048)
        monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_SM_SHARE", 0)  # whatever the row count and device
        monkeypatch.setattr(knn_mod, "KNN_THRESHOLD_ROWS", name == "whole-row-threshold")
        return name
    monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_MAX_KEYS", 0)
    real = knn_mod.knn_launch_config
    buffered = name == "buffered"

    def cfg(kp):
        bm, bn, nw, _ = real(kp)
        return bm, bn, nw, buffered

    monkeypatch.setattr(knn_mod, "knn_launch_config", cfg)
    return name


@pytest.fixture(params=["buffered", "registers", "whole-row", "whole-row-threshold"])
def path(request, monkeypatch):
    return _force_path(request.param, monkeypatch)


@pytest.fixture(params=["buffered", "registers"])
def streaming_path(request, monkeypatch):
    """The streaming helpers only (the key-range splits apply to them)."""
    return _force_path(request.param, monkeypatch)


@pytest.mark.parametrize("case", CASES, ids=[_case_id(c) for c in CASES])
def test_matches_oracle(case, path, gen):
    B, M, N, k, use_inv, lim_kind = case
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    inv = rand_invalid(gen, B, N) if use_inv else None
    if lim_kind == "float":
        lim = 9.0
    elif lim_kind == "tensor":
        lim = torch.rand(B, M, generator=gen) * 20.0
    else:
        lim = None
    check(q, kv, k, inv, lim, seed=gen.initial_seed())


SPLIT_CASES = [c for c in CASES if c[2] >= 100]


@pytest.mark.parametrize("splits", [2, 3])
@pytest.mark.parametrize("case", SPLIT_CASES, ids=[_case_id(c) for c in SPLIT_CASES])
def test_split_key_ranges_match_oracle(case, splits, streaming_path, gen, monkeypatch):
    """Keys split over several programs, then one merge launch (KNN_SPLITS; off by default): the same selection, ties and limits included; a split may hold fewer
    valid keys than k, or none."""
    monkeypatch.setattr(knn_mod, "KNN_SPLITS", splits)
    calls = []
    real = knn_mod._knn_merge_splits_kernel

    class Spy:
        def __getitem__(self, grid):
            calls.append(grid)
            return real[grid]

    monkeypatch.setattr(knn_mod, "_knn_merge_splits_kernel", Spy())
    B, M, N, k, use_inv, lim_kind = case
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    kv[:, -N // 4:, :2] += 1e4  # the last split's keys far away: its list loses the merge
    inv = rand_invalid(gen, B, N) if use_inv else None
    lim = torch.rand(B, M, generator=gen) * 20.0 if lim_kind == "tensor" else (9.0 if lim_kind == "float" else None)
    check(q, kv, k, inv, lim, seed=gen.initial_seed())
    assert len(calls) == 1


@pytest.mark.parametrize("path_name,splits", [("buffered", 1), ("buffered", 2), ("registers", 1), ("registers", 2),
                                              ("whole-row", 1), ("whole-row-threshold", 1)],
                         ids=["buffered", "buffered-split", "registers", "registers-split", "whole-row",
                              "whole-row-threshold"])
def test_q_invalid_masks_whole_rows(path_name, splits, gen, monkeypatch):
    """q_invalid (here strided): every slot of a flagged query masked, its indices and every other
    query's selection those of the call without it; the reference agrees (whole lists and the
    split merge)."""
    _force_path(path_name, monkeypatch)
    monkeypatch.setattr(knn_mod, "KNN_SPLITS", splits)
    B, M, N, k = 2, 37, 150, 11
    q, kv = rand_pose(gen, B, M), rand_pose(gen, B, N)
    inv = rand_invalid(gen, B, N)
    q_inv = (torch.rand(M, B, generator=gen) < 0.3).t()  # [B, M], not contiguous
    lim = torch.rand(B, M, generator=gen) * 20.0
    dev = lambda t: t.to(DEVICE)  # noqa: E731
    plain_idx, plain_masked = check(q, kv, k, inv, lim, seed=gen.initial_seed())
    idx, masked = knn_select_triton(dev(q), dev(kv), k, kv_invalid=dev(inv), dist_limit=dev(lim),
                                    q_invalid=dev(q_inv))
    assert torch.equal(idx.cpu(), plain_idx)
    assert torch.equal(masked.cpu(), plain_masked | q_inv[:, :, None])
    ref_idx, ref_masked = kk.knn_select(q, kv, k, kv_invalid=inv, dist_limit=lim, q_invalid=q_inv,
                                        backend="reference")
    assert torch.equal(ref_masked, masked.cpu())
    assert torch.equal(ref_idx[~ref_masked], idx.cpu()[~ref_masked])


@pytest.mark.parametrize("q_inv,exc", [
    (torch.zeros(2, 4, dtype=torch.uint8), TypeError),
    (torch.zeros(2, 5, dtype=torch.bool), ValueError),
    (torch.zeros(4, dtype=torch.bool), ValueError),
    ([[False] * 4] * 2, TypeError),
    (torch.zeros(2, 4, dtype=torch.bool, device="meta"), ValueError),
], ids=["uint8", "wrong_m", "rank1", "list", "device"])
def test_bad_q_invalid(q_inv, exc):
    q, kv = _ok()
    with pytest.raises(exc, match="q_invalid"):
        knn_select_triton(q, kv, 3, q_invalid=q_inv)
    with pytest.raises(exc, match="q_invalid"):
        kk.knn_select(q, kv, 3, q_invalid=q_inv, backend="reference")


def test_split_count_heuristic(monkeypatch):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(knn_mod, "sm_count", lambda device: 132)
    with graph_mode():
        assert knn_mod.knn_split_count(32, 1128, cuda) == (1, 1128)  # off by default (session 29)
    monkeypatch.setattr(knn_mod, "KNN_SPLITS", None)
    assert knn_mod.knn_split_count(32, 1128, cuda) == (1, 1128)  # the heuristic: in graph_mode only
    with graph_mode():
        assert knn_mod.knn_split_count(32, 1128, cpu) == (1, 1128)  # ... on CUDA
        # the streaming step's anchor selection (64 queries, 2 rows a block) and agents-to-map (4 a block)
        assert knn_mod.knn_split_count(32, 1128, cuda) == (4, 288)
        assert knn_mod.knn_split_count(16, 1064, cuda) == (4, 288)
        assert knn_mod.knn_split_count(4, 64, cuda)[0] == 1  # few keys: one program's work
        assert knn_mod.knn_split_count(400, 1128, cuda)[0] == 1  # enough programs already
    monkeypatch.setattr(knn_mod, "KNN_SPLITS", 8)
    assert knn_mod.knn_split_count(400, 1000, cuda) == (8, 128)
    assert knn_mod.knn_split_count(400, 40, cuda) == (2, 32)  # at least 32 keys a split


@pytest.mark.parametrize("order", ["far_first", "near_first"])
def test_streaming_order(order, path, gen):
    """Keys sorted by distance: every tile merges (far_first) or most skip."""
    B, M, N, k = 2, 4, 260, 9
    q = torch.zeros(B, M, 3)
    q[..., :2] = torch.rand(B, M, 2, generator=gen) * 0.1
    r = torch.sort(torch.rand(N, generator=gen) * 50.0, descending=(order == "far_first")).values
    ang = torch.rand(N, generator=gen) * 6.283
    kv = torch.stack([r * torch.cos(ang), r * torch.sin(ang), torch.zeros(N)], -1)
    kv = kv[None].expand(B, N, 3).contiguous()
    check(q, kv, k, seed=gen.initial_seed())


# --------------------------------------------------------------------------
# ties, invalid keys, degenerate shapes
# --------------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 5, 37], ids=lambda k: f"k{k}")
def test_exact_ties_lower_index_wins(k, path, gen):
    B, M, N = 2, 6, 150
    # positions on a coarse integer grid: many exactly equal distances
    q = torch.randint(-3, 4, (B, M, 3), generator=gen).float()
    kv = torch.randint(-3, 4, (B, N, 3), generator=gen).float()
    # plus exact duplicates of earlier keys at later indices
    kv[:, 100:, :] = kv[:, :50, :]
    check(q, kv, k, seed=gen.initial_seed())


def test_all_keys_same_position(path):
    B, M, N, k = 1, 3, 90, 37
    q = torch.zeros(B, M, 3)
    kv = torch.ones(B, N, 3)
    idx, masked = check(q, kv, k)
    assert not masked.any()
    assert torch.equal(idx, torch.arange(k).expand(B, M, k))


@pytest.mark.parametrize("k", [2, 9, 10, 11, 17, 20], ids=lambda k: f"k{k}")
def test_ties_straddling_the_kth_distance(k, path):
    """Keys on integer points of rings of 3, 7, 10 and 4 exactly equal squared distances (1, 25,
    50, 100), in shuffled index order: the k-th nearest falls inside a ring (k = 2, 9, 17), at its
    end (10, 20) or at its start (11), so the selection must cut a tie exactly, by index (the
    threshold plan's prefix count)."""
    rings = [[(1, 0), (0, 1), (-1, 0)],
             [(5, 0), (0, 5), (-5, 0), (0, -5), (3, 4), (4, 3), (-3, 4)],
             [(5, 5), (1, 7), (7, 1), (-5, 5), (-1, 7), (-7, 1), (5, -5), (1, -7), (7, -1), (-5, -5)],
             [(10, 0), (0, 10), (6, 8), (8, 6)]]
    points = torch.tensor([p for ring in rings for p in ring], dtype=torch.float32)
    order = torch.randperm(len(points), generator=torch.Generator().manual_seed(5))
    kv = torch.cat([points[order], torch.zeros(len(points), 1)], -1)[None].expand(2, -1, -1).contiguous()
    q = torch.zeros(2, 2, 3)
    idx, masked = check(q, kv, k)
    d2 = (points[order] ** 2).sum(-1)
    assert not masked.any() and torch.equal(d2[idx[0, 0]], d2.sort().values[:k])


def test_fewer_valid_than_k(path, gen):
    B, M, N, k = 3, 5, 80, 36
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    inv = torch.ones(B, N, dtype=torch.bool)
    inv[0, [3, 40, 79]] = False
    inv[1, :20] = False
    idx, masked = check(q, kv, k, inv, seed=gen.initial_seed())
    assert int((~masked[0]).sum(-1).max()) == 3
    assert int((~masked[1]).sum(-1).max()) == 20
    assert masked[2].all()


def test_all_keys_invalid(gen):
    B, M, N, k = 2, 4, 50, 5
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    inv = torch.ones(B, N, dtype=torch.bool)
    idx, masked = check(q, kv, k, inv, seed=gen.initial_seed())
    assert masked.all()


def test_k_larger_than_n(gen):
    B, M, N, k = 2, 3, 6, 37
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    idx, masked = check(q, kv, k, seed=gen.initial_seed())
    assert not masked[..., :N].any() and masked[..., N:].all()


def test_n_zero():
    q = torch.randn(2, 3, 3, device=DEVICE)
    kv = torch.empty(2, 0, 3, device=DEVICE)
    inv = torch.empty(2, 0, dtype=torch.bool, device=DEVICE)
    idx, masked = knn_select_triton(q, kv, 4, kv_invalid=inv, dist_limit=1.0)
    assert idx.shape == (2, 3, 4) and masked.shape == (2, 3, 4)
    assert (idx == 0).all() and masked.all()


@pytest.mark.parametrize("B,M", [(0, 3), (2, 0), (0, 0)], ids=["B0", "M0", "B0M0"])
def test_empty_queries(B, M):
    q = torch.randn(B, M, 3, device=DEVICE)
    kv = torch.randn(B, 7, 3, device=DEVICE)
    lim = torch.ones(B, M, device=DEVICE)
    idx, masked = knn_select_triton(q, kv, 3, dist_limit=lim)
    assert idx.shape == (B, M, 3) and idx.dtype == torch.int64
    assert masked.shape == (B, M, 3) and masked.dtype == torch.bool


def test_non_finite_poses(path, gen):
    B, M, N, k = 2, 6, 70, 5
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    kv[0, 3, 0] = NAN
    kv[0, 5, 1] = INF
    kv[0, 7, 0] = -INF
    kv[1, :60, 0] = NAN  # fewer finite keys than ... still >= k
    kv[1, 60:66, 1] = INF  # only 4 finite keys in batch 1 -> masked tail
    kv[0, 10, :2] = 1e30  # finite pose, d2 overflows to inf
    q[0, 1, 0] = NAN  # NaN query: everything masked
    q[1, 2, 1] = INF  # inf query: everything masked
    q[0, 4, :2] = kv[0, 3, :2].nan_to_num(0.0)  # query near the NaN key
    idx, masked = check(q, kv, k, seed=gen.initial_seed())
    assert masked[0, 1].all() and masked[1, 2].all()
    assert masked[1].sum(-1).min() >= 1


def test_inf_query_with_inf_keys():
    # inf - inf = NaN distances must not produce garbage
    q = torch.tensor([[[INF, INF, 0.0], [0.0, 0.0, 0.0]]])
    kv = torch.tensor([[[INF, INF, 0.0], [1.0, 1.0, 0.0], [-INF, 2.0, 0.0], [NAN, NAN, 0.0]]])
    idx, masked = check(q, kv, 3)
    assert masked[0, 0].all()
    assert masked[0, 1].tolist() == [False, True, True]


# --------------------------------------------------------------------------
# distance limit
# --------------------------------------------------------------------------
@pytest.mark.parametrize("lim", [-1.0, 0.0, 2.5, INF, -INF, NAN, 1e30],
                         ids=["neg", "zero", "pos", "inf", "neginf", "nan", "huge"])
def test_scalar_limits(lim, gen):
    B, M, N, k = 2, 5, 40, 7
    q = torch.randint(-2, 3, (B, M, 3), generator=gen).float()
    kv = torch.randint(-2, 3, (B, N, 3), generator=gen).float()  # d2 == 0 occurs
    idx, masked = check(q, kv, k, lim=lim, seed=gen.initial_seed())
    if lim < 0:
        assert masked.all()
    if lim != lim or lim == INF:
        assert not masked.any()


def test_tensor_limit_special_values(gen):
    B, M, N, k = 2, 6, 60, 6
    q = rand_pose(gen, B, M, scale=3.0)
    kv = rand_pose(gen, B, N, scale=3.0)
    lim = torch.tensor([[1.0, -1.0, INF, NAN, 0.0, -INF], [2.0, 3.0, 0.5, 1e-3, 4.0, 100.0]],
                       dtype=torch.float64)  # float64 limit -> cast to fp32
    idx, masked = check(q, kv, k, lim=lim, seed=gen.initial_seed())
    assert masked[0, 1].all() and masked[0, 5].all()
    assert not masked[0, 2].any() and not masked[0, 3].any()


def test_strided_limit(gen):
    B, M, N, k = 2, 5, 40, 4
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    lim = (torch.rand(M, B, generator=gen) * 10.0).t()  # non-contiguous
    check(q, kv, k, lim=lim, seed=gen.initial_seed())


# --------------------------------------------------------------------------
# dtypes and layouts
# --------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16],
                         ids=["f64", "f16", "bf16"])
def test_other_float_dtypes(dtype, gen):
    B, M, N, k = 2, 5, 60, 6
    q = rand_pose(gen, B, M, dtype=dtype)
    kv = rand_pose(gen, B, N, dtype=dtype)
    inv = rand_invalid(gen, B, N)
    check(q, kv, k, inv, lim=8.0, seed=gen.initial_seed())


def test_mixed_dtypes(gen):
    q = rand_pose(gen, 2, 4, dtype=torch.float64)
    kv = rand_pose(gen, 2, 33, dtype=torch.float16)
    check(q, kv, 5, seed=gen.initial_seed())


def test_non_contiguous_inputs(gen):
    B, M, N, k = 2, 7, 90, 8
    q_big = torch.randn(M, B, 5, generator=gen) * 10.0
    kv_big = torch.randn(B, 2 * N, 4, generator=gen) * 10.0
    q = q_big.transpose(0, 1)[..., 1:4]  # [B, M, 3], strides (5, 5*B, 1)
    kv = kv_big[:, ::2, :3]  # [B, N, 3], strides (8N, 8, 1)
    inv = (torch.rand(B, 2 * N, generator=gen) < 0.2)[:, 1::2]
    assert not q.is_contiguous() and not kv.is_contiguous() and not inv.is_contiguous()
    check(q, kv, k, inv, seed=gen.initial_seed())


@pytest.mark.parametrize("plan", ["default", "whole-row-threshold"])
def test_outputs_fully_written(plan, monkeypatch, gen):
    """Poison torch.empty (outputs and scratch): every output slot must be overwritten."""
    if plan != "default":
        _force_path(plan, monkeypatch)
    real_empty = torch.empty

    def poisoned(*args, **kwargs):
        t = real_empty(*args, **kwargs)
        if t.dtype == torch.int64:
            t.fill_(-123456789)
        elif t.dtype == torch.bool:
            t.view(torch.uint8).fill_(0xAB)
        return t

    monkeypatch.setattr(torch, "empty", poisoned)
    B, M, N, k = 3, 9, 20, 37  # k > N: padding slots too
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    idx, masked = check(q, kv, k, rand_invalid(gen, B, N), seed=gen.initial_seed())
    assert masked[..., N:].all()


# --------------------------------------------------------------------------
# the device helpers, as a fused kernel would call them (one row / program)
# --------------------------------------------------------------------------
import triton  # noqa: E402
import triton.language as tl  # noqa: E402

from knarpe_kernels.triton.knn import (  # noqa: E402
    knn_buffer_cap, knn_decode, knn_topk_packed, knn_topk_packed_buffered)


@triton.jit
def _one_row_kernel(q_ptr, kv_ptr, inv_ptr, lim_ptr, idx_ptr, msk_ptr, buf_ptr, M, N, K,
                    HAS_INVALID: tl.constexpr, KP: tl.constexpr, BLOCK_N: tl.constexpr,
                    BUFFERED: tl.constexpr, CAP: tl.constexpr, EXACT_D2: tl.constexpr):
    m = tl.program_id(0)
    b = tl.program_id(1).to(tl.int64)
    row = b * M + m
    one = tl.arange(0, 1)
    qx = tl.load(q_ptr + row * 3 + one)
    qy = tl.load(q_ptr + row * 3 + 1 + one)
    if BUFFERED:
        best = knn_topk_packed_buffered(qx, qy, kv_ptr + b * N * 3, inv_ptr + b * N, N, K, 3, 1, 1,
                                        buf_ptr + row * CAP, HAS_INVALID, KP, BLOCK_N, CAP, EXACT_D2)
    else:
        best = knn_topk_packed(qx, qy, kv_ptr + b * N * 3, inv_ptr + b * N, N, K, 3, 1, 1,
                               HAS_INVALID, KP, BLOCK_N, EXACT_D2)
    lim = tl.load(lim_ptr + row + one)
    idx, masked = knn_decode(best, N, lim * tl.abs(lim), True)
    c = tl.arange(0, KP)[None, :]
    tl.store(idx_ptr + row * K + c, idx, mask=c < K)
    tl.store(msk_ptr + row * K + c, masked, mask=c < K)


@pytest.mark.parametrize("buffered", [False, True], ids=["registers", "buffered"])
@pytest.mark.parametrize("k,block_n", [(1, 16), (5, 8), (37, 64), (70, 256), (70, 16)],
                         ids=["k1-bn16", "k5-bn8", "k37-bn64", "k70-bn256", "k70-bn16"])
def test_device_helper_one_row_per_program(k, block_n, buffered, gen):
    B, M, N = 2, 5, 157
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    inv = rand_invalid(gen, B, N)
    lim = torch.rand(B, M, generator=gen) * 15.0
    kp = triton.next_power_of_2(k)
    if not buffered:
        block_n = max(block_n, kp)
    cap = knn_buffer_cap(kp, block_n)
    idx = torch.full((B, M, k), -1, dtype=torch.int64, device=DEVICE)
    masked = torch.zeros((B, M, k), dtype=torch.bool, device=DEVICE)
    scratch = torch.full((B * M * cap,), 12345, dtype=torch.int64, device=DEVICE)
    _one_row_kernel[(M, B)](q.to(DEVICE), kv.to(DEVICE), inv.to(DEVICE), lim.to(DEVICE), idx, masked, scratch,
                            M, N, k, HAS_INVALID=True, KP=kp, BLOCK_N=block_n, BUFFERED=buffered, CAP=cap,
                            EXACT_D2=DEVICE == "cuda")
    ref_idx, ref_masked = oracle(q, kv, k, inv, lim)
    idx, masked = idx.cpu(), masked.cpu()
    assert torch.equal(masked, ref_masked), f"seed={gen.initial_seed()}"
    assert torch.equal(torch.where(ref_masked, 0, idx), torch.where(ref_masked, 0, ref_idx)), \
        f"seed={gen.initial_seed()}"
    assert int(idx.min()) >= 0 and int(idx.max()) < N


# --------------------------------------------------------------------------
# large cases, compiled kernel only
# --------------------------------------------------------------------------
GPU_KS = [1, 2, 3, 7, 8, 16, 31, 33, 64, 100, 128, 200, 256, 500, 512, 777, 1024]


@cuda_only
@pytest.mark.parametrize("k", GPU_KS + [f"other_path-{k}" for k in (1, 8, 33, 100, 500, 1024)])
def test_gpu_k_sweep(k, monkeypatch, gen):
    if isinstance(k, str):  # the non-default helper for a few k
        real = knn_mod.knn_launch_config
        monkeypatch.setattr(knn_mod, "knn_launch_config", lambda kp: real(kp)[:3] + (not real(kp)[3],))
        k = int(k.split("-")[1])
    B, M, N = 3, 45, 3001
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    inv = rand_invalid(gen, B, N, p=0.1)
    lim = torch.rand(B, M, generator=gen) * 25.0
    check(q, kv, k, inv, lim, seed=gen.initial_seed())
    # grid-snapped positions: many exact ties
    check(q.round(), kv.round(), k, inv, seed=gen.initial_seed())


def test_whole_row_config_by_key_count(monkeypatch):
    """Whole rows up to KNN_WHOLE_ROW_MAX_KEYS keys (and list lengths), the streaming configs past
    it; the tile covers the row and the list."""
    monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_MAX_KEYS", 2048)
    assert knn_mod.knn_whole_row_config(512, 1128) == (1, 2048, 8, False)
    assert knn_mod.knn_whole_row_config(64, 40) == (1, 64, 1, False)
    assert knn_mod.knn_whole_row_config(1024, 70) == (1, 1024, 4, False)  # the list is the wider
    assert knn_mod.knn_whole_row_config(2, 2048) == (1, 2048, 8, False)
    assert knn_mod.knn_whole_row_config(64, 2049) is None
    assert knn_mod.knn_whole_row_config(4096, 100) is None
    monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_MAX_KEYS", 0)
    assert knn_mod.knn_whole_row_config(64, 40) is None


def test_whole_rows_taken_where_the_streaming_plan_leaves_sms_idle(monkeypatch):
    """The launcher's rule: whole rows where the streaming plan's (batch, row-block) tiles would
    fill at most 1/16 of a GPU's SMs (HPTR's light and agent selections of a 64-agent streaming
    step), never on the interpreter unless the share is 0; the kernel then really runs on whole
    rows, and on the streaming plan past the key limit."""
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(knn_mod, "sm_count", lambda device: 132)
    monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_SM_SHARE", 16)
    assert knn_mod.whole_rows_pay(5, cuda)  # lights to map: 40 rows, 8 a block
    assert knn_mod.whole_rows_pay(8, cuda)
    assert not knn_mod.whole_rows_pay(9, cuda)
    assert not knn_mod.whole_rows_pay(32, cuda)  # anchors to all tokens, 64 agents: 2 rows a block
    assert not knn_mod.whole_rows_pay(1, cpu)
    monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_SM_SHARE", 0)
    assert knn_mod.whole_rows_pay(10_000, cuda) and knn_mod.whole_rows_pay(10_000, cpu)

    tiles = []  # (batch, row-block) tiles of each launch: 3 rows on whole rows, 1 block streaming
    real = knn_mod._num_programs
    monkeypatch.setattr(knn_mod, "_num_programs", lambda device, num_tiles, num_warps: (
        tiles.append(num_tiles), real(device, num_tiles, num_warps))[1])
    g = torch.Generator().manual_seed(0)
    q, kv = rand_pose(g, 1, 3), rand_pose(g, 1, 70)
    ref = oracle(q, kv, 5)
    q, kv = q.to(DEVICE), kv.to(DEVICE)
    assert torch.equal(knn_select_triton(q, kv, 5)[0].cpu(), ref[0])  # share 0: whole rows
    monkeypatch.setattr(knn_mod, "KNN_WHOLE_ROW_MAX_KEYS", 64)
    assert torch.equal(knn_select_triton(q, kv, 5)[0].cpu(), ref[0])  # 70 keys past the limit: streaming
    assert tiles == [3, 1]


@cuda_only
@pytest.mark.parametrize("plan", ["whole-row", "whole-row-threshold"])
@pytest.mark.parametrize("N", [1, 40, 1128, 2048])
@pytest.mark.parametrize("k", [1, 7, 36, 72, 144, 360, 1024], ids=lambda k: f"k{k}")
def test_gpu_whole_rows(k, N, plan, monkeypatch, gen):
    """The whole-row selection compiled (either plan), HPTR's k at its key counts and the limits."""
    _force_path(plan, monkeypatch)
    B, M = 3, 67
    q = rand_pose(gen, B, M)
    kv = rand_pose(gen, B, N)
    inv = rand_invalid(gen, B, N, p=0.1)
    lim = torch.rand(B, M, generator=gen) * 25.0
    check(q, kv, k, inv, lim, seed=gen.initial_seed())
    check(q.round(), kv.round(), k, inv, seed=gen.initial_seed())  # many exact ties


@cuda_only
@pytest.mark.parametrize("k", [1000, 1024])
def test_gpu_large_n(k, gen):
    B, M, N = 2, 19, 65536 + 17
    q = rand_pose(gen, B, M, scale=100.0)
    kv = rand_pose(gen, B, N, scale=100.0)
    inv = rand_invalid(gen, B, N, p=0.2)
    check(q, kv, k, inv, seed=gen.initial_seed())


@cuda_only
def test_gpu_batch_offsets_beyond_int32(gen):
    """kv_pose with B*N*3 > 2**31 elements: batch offsets must be 64-bit."""
    B, N, M, k = 2**15, 2**15, 1, 4
    if torch.cuda.get_device_properties(0).total_memory < 24 * 2**30:
        pytest.skip("needs ~14 GB of GPU memory")
    kv = torch.randn(B, N, 3, device="cuda", dtype=torch.float16) * 10
    q = torch.randn(B, M, 3, device="cuda", dtype=torch.float16) * 10
    idx, masked = knn_select_triton(q, kv, k)
    for b in [0, 1, B // 2, B - 2, B - 1]:
        ref_idx, ref_masked = oracle(q[b:b + 1].cpu(), kv[b:b + 1].cpu(), k)
        assert torch.equal(masked[b:b + 1].cpu(), ref_masked)
        assert torch.equal(idx[b:b + 1].cpu(), ref_idx), f"batch {b}"


# --------------------------------------------------------------------------
# argument validation and device rule
# --------------------------------------------------------------------------
def _ok():
    return torch.randn(2, 4, 3), torch.randn(2, 9, 3)


@pytest.mark.parametrize("which,bad,exc,words", [
    ("q", torch.randn(2, 4, 2), ValueError, "q_pose"),
    ("q", torch.randn(4, 3), ValueError, "q_pose"),
    ("q", torch.randint(0, 3, (2, 4, 3)), TypeError, "q_pose"),
    ("q", [[0.0, 0.0, 0.0]], TypeError, "q_pose"),
    ("kv", torch.randn(2, 9, 4), ValueError, "kv_pose"),
    ("kv", torch.randn(3, 9, 3), ValueError, "kv_pose"),
    ("kv", torch.zeros(2, 9, 3, dtype=torch.int32), TypeError, "kv_pose"),
], ids=["q_last_dim", "q_rank", "q_int", "q_list", "kv_last_dim", "kv_batch", "kv_int"])
def test_bad_poses(which, bad, exc, words):
    q, kv = _ok()
    if which == "q":
        q = bad
    else:
        kv = bad
    with pytest.raises(exc, match=words):
        knn_select_triton(q, kv, 3)


@pytest.mark.parametrize("k,exc", [(0, ValueError), (-2, ValueError), (2.0, TypeError), (True, TypeError),
                                   ("3", TypeError), (None, TypeError), (knn_mod.MAX_K + 1, ValueError)],
                         ids=["zero", "neg", "float", "bool", "str", "none", "too_big"])
def test_bad_k(k, exc):
    q, kv = _ok()
    with pytest.raises(exc, match="k must"):
        knn_select_triton(q, kv, k)


@pytest.mark.parametrize("inv,exc", [
    (torch.zeros(2, 9, dtype=torch.uint8), TypeError),
    (torch.zeros(2, 8, dtype=torch.bool), ValueError),
    (torch.zeros(9, dtype=torch.bool), ValueError),
    (torch.zeros(2, 9, 1, dtype=torch.bool), ValueError),
    ([[False] * 9] * 2, TypeError),
], ids=["uint8", "short", "rank1", "rank3", "list"])
def test_bad_kv_invalid(inv, exc):
    q, kv = _ok()
    with pytest.raises(exc, match="kv_invalid"):
        knn_select_triton(q, kv, 3, kv_invalid=inv)


@pytest.mark.parametrize("lim,exc", [
    (torch.ones(2, 5), ValueError),
    (torch.ones(4), ValueError),
    (torch.tensor(1.0), ValueError),
    (torch.ones(2, 4, dtype=torch.int64), TypeError),
    (torch.ones(2, 4, dtype=torch.bool), TypeError),
    ("1.0", TypeError),
    (True, TypeError),
], ids=["wrong_m", "rank1", "scalar_tensor", "int_tensor", "bool_tensor", "str", "bool"])
def test_bad_dist_limit(lim, exc):
    q, kv = _ok()
    with pytest.raises(exc, match="dist_limit"):
        knn_select_triton(q, kv, 3, dist_limit=lim)


def test_int_dist_limit_accepted(gen):
    q, kv = _ok()
    check(q, kv, 3, lim=2)


@pytest.mark.parametrize("which", ["kv", "inv", "lim"])
def test_device_mismatch(which):
    q, kv = _ok()
    inv = torch.zeros(2, 9, dtype=torch.bool)
    lim = torch.ones(2, 4)
    if which == "kv":
        kv = kv.to("meta")
    elif which == "inv":
        inv = inv.to("meta")
    else:
        lim = lim.to("meta")
    name = {"kv": "kv_pose", "inv": "kv_invalid", "lim": "dist_limit"}[which]
    with pytest.raises(ValueError, match=f"{name}.*device"):
        knn_select_triton(q, kv, 3, kv_invalid=inv, dist_limit=lim)


def test_cpu_without_interpreter_raises(monkeypatch):
    q, kv = _ok()
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET=1"):
        knn_select_triton(q, kv, 3)
