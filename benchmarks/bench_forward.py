"""Forward and KNN timings (and the measuring tools gpu_check and bench_backward share).

Run through the GPU check (``python benchmarks/gpu_check.py --out OUT --only forward,knn``);
``python benchmarks/bench_forward.py --out OUT [--quick]`` is the same thing.

Implementations timed per case and precision variant:

    ref-eager       pure PyTorch: dense distances + torch.topk (reference.knn_select), then the
                    reference attention (what the published code does, with k/v projected once)
    ref-eager-pkg   backend="reference" as the package dispatches it (on CUDA its knn_select is
                    the Triton KNN kernel); CUDA only
    ref-compiled    ref-eager under torch.compile (compile time recorded separately)
    triton-fused    backend="triton", the KNN selection inside the fused kernel
    triton-preknn   backend="triton" with knn=(idx, masked) computed beforehand (a layer stack
                    reusing its neighbour lists)
    triton-graph    triton-fused captured in a CUDA graph and replayed (launch overhead removed)
    triton-module-graphs
                    triton-fused called eagerly on ``KnarpeAttention(cuda_graphs=True)``: the
                    module replays its own graph of the call (knarpe_kernels.graphed; host work,
                    input copies and the output's copy included); CUDA only
    ref-graph       ref-eager-pkg (the package's reference backend) captured and replayed the
                    same way: the device-time comparison the eager rows' host time hides

Times are medians of ``triton.testing.do_bench`` (CUDA events, L2 flushed before every run);
memory is the growth of ``max_memory_allocated`` over the memory allocated before the call
(the op's extra memory, output included).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import statistics
import sys
import time
import traceback
import zlib
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks import cases as C  # noqa: E402

# --------------------------------------------------------------------------------------------
# context, logging, results written incrementally, crash-safe progress state
# --------------------------------------------------------------------------------------------
FATAL_CUDA_MARKERS = ("illegal memory access", "illegal address", "unspecified launch failure",
                      "device-side assert", "misaligned address", "illegal instruction",
                      "cuda_error_launch", "launch timed out", "uncorrectable ecc", "hardware stack error",
                      "stream is capturing", "capture_invalidated", "capture invalidated")


class FatalCudaError(RuntimeError):
    """The CUDA context is unusable: the phase process must exit (gpu_check restarts it)."""


class ItemTimeout(BaseException):
    """An item's alarm (time_limit). A BaseException, as KeyboardInterrupt is, so that the
    ``except Exception`` of a sub-step (check_one records each path's error and goes on) cannot
    swallow it and run the item's next steps with no alarm left: it ends the whole item, in
    Ctx.item."""


def is_fatal_cuda(exc: BaseException) -> bool:
    text = f"{type(exc).__name__}: {exc}".lower()
    return any(m in text for m in FATAL_CUDA_MARKERS)


def err_str(exc: BaseException, limit: int = 600) -> str:
    text = f"{type(exc).__name__}: {exc}".strip().replace("\n", " | ")
    return text if len(text) <= limit else text[:limit] + " ..."


def slugify(name: str) -> str:
    out = "".join(ch.lower() if ch.isalnum() else "-" for ch in name)
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-") or "device"


def _atomic_write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, default=_json_default)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, (torch.dtype, torch.device)):
        return str(o)
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    return repr(o)


def _clean(v):
    """JSON-safe: non-finite floats become strings ("inf", "nan")."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


class Results:
    """One results file ``<slug>-<kind>.json``: {"meta": {...}, "rows": [...]}, rewritten after
    every row (atomically), so a killed run keeps what it measured."""

    def __init__(self, path: Path, meta: Dict):
        self.path = path
        self.rows: List[Dict] = []
        self.meta = dict(meta)
        if path.exists():
            try:
                old = json.loads(path.read_text())
                self.rows = old.get("rows", [])
                self.meta = {**old.get("meta", {}), **self.meta}
            except Exception:
                pass
        self._flush()

    def add(self, row: Dict) -> None:
        row = _clean(dict(row))
        row.setdefault("time", time.strftime("%H:%M:%S"))
        self.rows.append(row)
        self._flush()

    def _flush(self) -> None:
        _atomic_write_json(self.path, {"meta": self.meta, "rows": self.rows})


class State:
    """Which items a phase finished, and which one it is inside (so that a phase process that
    dies is restarted past the item that killed it)."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.data = {"done": [], "current": None, "restarts": 0}
        if path.exists():
            try:
                self.data.update(json.loads(path.read_text()))
            except Exception:
                pass
        self._done = set(self.data["done"])

    def is_done(self, key: str) -> bool:
        return key in self._done

    def begin(self, key: str, kind: str, base: Dict) -> None:
        self.data["current"] = {"key": key, "kind": kind, "base": _clean(base), "since": time.time()}
        _atomic_write_json(self.path, self.data)

    def finish(self, key: str) -> None:
        self._done.add(key)
        self.data["done"] = sorted(self._done)
        self.data["current"] = None
        _atomic_write_json(self.path, self.data)


@dataclasses.dataclass
class Variant:
    name: str
    module_dtype: torch.dtype
    input_dtype: torch.dtype
    autocast: Optional[torch.dtype]
    tf32: bool
    mm_key: str
    compute_bytes: int
    input_bytes: int

    @property
    def compute_dtype(self) -> torch.dtype:
        return self.autocast or self.module_dtype


VARIANTS = {
    "fp32": Variant("fp32", torch.float32, torch.float32, None, False, "fp32_tflops", 4, 4),
    "bf16-autocast": Variant("bf16-autocast", torch.float32, torch.float32, torch.bfloat16, False, "bf16_tflops", 2, 4),
    "bf16-cast": Variant("bf16-cast", torch.bfloat16, torch.bfloat16, None, False, "bf16_tflops", 2, 2),
    "fp32-tf32": Variant("fp32-tf32", torch.float32, torch.float32, None, True, "tf32_tflops", 4, 4),
}


class Ctx:
    """Everything a phase needs: arguments, device, output files, deadline, ceilings."""

    def __init__(self, args, phase: str):
        self.args = args
        self.phase = phase
        self.device = torch.device(args.device)
        self.is_cuda = self.device.type == "cuda"
        self.quick = bool(args.quick)
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.slug = args.slug
        self.deadline = float(args.deadline) if getattr(args, "deadline", None) else math.inf
        self.log_path = self.out / "gpu_check.log"
        self.interp = os.environ.get("TRITON_INTERPRET") == "1"
        env_path = self.out / f"{self.slug}-env.json"
        self.env = json.loads(env_path.read_text()) if env_path.exists() else {"meta": {}, "ceilings": {}}
        self.ceilings = self.env.get("ceilings", {})
        self.state = State(self.out / ".state" / f"{phase}.json")
        self._results: Dict[str, Results] = {}
        self.warmup_ms = args.warmup_ms
        self.rep_ms = args.rep_ms

    # -- output --------------------------------------------------------------------------
    def log(self, msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')} {self.phase}] {msg}"
        print(line, flush=True)
        with open(self.log_path, "a") as f:
            f.write(line + "\n")

    def results(self, kind: str) -> Results:
        if kind not in self._results:
            meta = dict(self.env.get("meta", {}))
            meta.update(kind=kind, quick=self.quick, ceilings=self.ceilings,
                        argv=" ".join(sys.argv[1:]))
            self._results[kind] = Results(self.out / f"{self.slug}-{kind}.json", meta)
        return self._results[kind]

    # -- time ----------------------------------------------------------------------------
    def remaining(self) -> float:
        return self.deadline - time.time()

    def variants(self, headline: bool = True) -> List[Variant]:
        names = ["fp32", "bf16-autocast"]
        if headline and not self.quick:
            names += ["bf16-cast", "fp32-tf32"]
        if self.args.variants:
            names = [n for n in self.args.variants.split(",") if n in VARIANTS]
        return [VARIANTS[n] for n in names]

    # -- run one item safely -------------------------------------------------------------
    def item(self, key: str, kind: str, base: Dict, fn: Callable[[], object], timeout_s: float = 90.0,
             results: Optional[Results] = None) -> Optional[object]:
        """Run ``fn`` once unless already done; record an error row if it raises.

        ``fn`` returns a row dict, a list of them (merged with ``base`` and recorded) or None.
        Returns fn's value (None on error / skip). A fatal CUDA error is recorded, then
        re-raised as FatalCudaError so the phase process exits and is restarted.
        """
        key = f"{kind}|{key}"
        results = results or self.results(kind)
        if self.state.is_done(key):
            return None
        if self.remaining() < 1.0:
            results.add({**base, "status": "skipped", "error": "time budget of the phase used up"})
            self.state.finish(key)
            return None
        self.state.begin(key, kind, base)
        limit = max(5.0, min(timeout_s, self.remaining() + 5.0))
        value = None
        fatal = None
        try:
            with time_limit(limit):
                _test_hooks(key)
                value = fn()
            rows = value if isinstance(value, list) else ([value] if isinstance(value, dict) else [])
            for row in rows:
                results.add({**base, **row})
        except FatalCudaError as exc:  # raised deliberately by fn (context already broken)
            fatal = exc
            results.add({**base, "status": "error", "error": err_str(exc)})
        except ItemTimeout as exc:
            # cut by the phase's budget (its limit below the item's own): not finished, not failed
            budget_cut = limit < timeout_s
            row = {**base, "status": "skipped" if budget_cut else "timeout",
                   "error": (f"the phase's time budget ran out {limit:.0f} s into the item (its own limit "
                             f"{timeout_s:.0f} s)" if budget_cut else err_str(exc))}
            results.add(row)
            self.log(f"  {row['status']}: {key}: {row['error']}")
            cleanup(self)
        except Exception as exc:  # noqa: BLE001 - every failure is recorded, never fatal to the run
            status = "timeout" if "ItemTimeout" in str(exc) else "error"  # an alarm another exception wraps
            if _unavailable(exc):
                status = "unavailable"
            row = {**base, "status": status, "error": err_str(exc)}
            root = root_cause(exc)
            if root is not exc:  # e.g. a capture invalidated by an error inside it: that error
                row["root_error"] = err_str(root)
            results.add(row)
            tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)[-6:])
            if root is not exc:
                tb = ("root cause:\n" + "".join(traceback.format_exception(type(root), root, root.__traceback__,
                                                                             chain=False)[-8:]) + "then:\n" + tb)
            self.log(f"  {status}: {key}: {err_str(exc, 300)}"
                     + (f" (first: {err_str(root, 300)})" if root is not exc else ""))
            with open(self.log_path, "a") as f:
                f.write(tb + "\n")
            if is_fatal_cuda(exc):
                fatal = exc
            else:
                cleanup(self)
        self.state.finish(key)
        if fatal is not None:
            raise FatalCudaError(err_str(fatal))
        return value


def root_cause(exc: BaseException) -> BaseException:
    """The first exception of ``exc``'s chain (``raise ... from`` or raised while handling): what
    went wrong first, e.g. inside a CUDA-graph capture whose end then reports it only as
    'operation failed due to a previous error during capture'."""
    seen = {id(exc)}
    while True:
        nxt = exc.__cause__ or exc.__context__
        if nxt is None or id(nxt) in seen:
            return exc
        seen.add(id(nxt))
        exc = nxt


def _test_hooks(key: str) -> None:
    """Fault injection for testing the harness itself: KNARPE_BENCH_CRASH=<substring of an item
    key> kills the process there (as a segfault would), KNARPE_BENCH_HANG=<substring> hangs,
    KNARPE_BENCH_HARD_HANG=<substring> hangs deaf to the item alarm (the phase process is then
    killed at the phase's hard end), KNARPE_BENCH_FATAL=<substring> raises a fake fatal CUDA error."""
    for var, action in (("KNARPE_BENCH_CRASH", "crash"), ("KNARPE_BENCH_HANG", "hang"), ("KNARPE_BENCH_FATAL", "fatal"),
                        ("KNARPE_BENCH_HARD_HANG", "hard-hang")):
        pat = os.environ.get(var)
        if pat and pat in key:
            if action == "crash":
                os._exit(139)
            if action == "hard-hang":  # deaf to the item alarm, like a hang inside a C call
                import ctypes

                signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
                while True:
                    ctypes.CDLL(None).sleep(1000)
            if action == "hang":
                while True:
                    time.sleep(1)
            raise RuntimeError("CUDA error: an illegal memory access was encountered (injected)")


def _unavailable(exc: BaseException) -> bool:
    text = str(exc)
    return "cannot run this call" in text or "not built yet" in text


def cleanup(ctx: "Ctx") -> None:
    import gc

    gc.collect()
    if ctx.is_cuda:
        try:
            torch.cuda.synchronize()
            torch.cuda.empty_cache()
        except Exception:  # noqa: BLE001
            pass


@contextlib.contextmanager
def time_limit(seconds: float):
    """Raise ItemTimeout in the main thread after ``seconds`` (SIGALRM; no-op elsewhere)."""
    if seconds is None or not math.isfinite(seconds) or not hasattr(signal, "setitimer"):
        yield
        return
    try:
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield
            return
    except Exception:  # noqa: BLE001
        pass

    def handler(signum, frame):
        raise ItemTimeout(f"item took longer than {seconds:.0f} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# --------------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------------
def sync(ctx: Ctx) -> None:
    if ctx.is_cuda:
        torch.cuda.synchronize()


def bench(ctx: Ctx, fn: Callable[[], object], warmup_ms: Optional[float] = None,
          rep_ms: Optional[float] = None) -> Dict[str, float]:
    """Median (and 20th / 80th percentiles) of fn's time in ms.

    CUDA: ``triton.testing.do_bench(fn, warmup, rep, return_mode="all")`` (CUDA events, L2
    flushed before each run). CPU: host clock, at least 3 runs; with ``rep_ms <= 0`` one run
    and no warm-up (a smoke run: CI checks that a script works, not how fast).
    """
    warmup_ms = ctx.warmup_ms if warmup_ms is None else warmup_ms
    rep_ms = ctx.rep_ms if rep_ms is None else rep_ms
    if ctx.is_cuda:
        import triton.testing

        times = triton.testing.do_bench(fn, warmup=warmup_ms, rep=rep_ms, return_mode="all")
    elif rep_ms <= 0:
        t0 = time.perf_counter()
        fn()
        times = [(time.perf_counter() - t0) * 1e3]
    else:
        t0 = time.perf_counter()
        fn()
        n_min = 1 if time.perf_counter() - t0 > 0.5 else 3  # the Triton interpreter: slow calls
        times = []
        t_end = time.perf_counter() + rep_ms / 1e3
        while len(times) < n_min or (time.perf_counter() < t_end and len(times) < 50):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    times = sorted(float(t) for t in times)
    q = lambda p: times[min(len(times) - 1, max(0, int(round(p * (len(times) - 1)))))]  # noqa: E731
    return {"ms": statistics.median(times), "p20_ms": q(0.2), "p80_ms": q(0.8), "n_runs": len(times)}


def back_to_back(ctx: Ctx, fn: Callable[[], object], calls: Optional[int] = None) -> Dict[str, float]:
    """ms per call over ``calls`` consecutive calls with nothing between them (CUDA: events around
    the whole loop, one sync at its end), and the host's ms per call to enqueue them (the loop's
    host time before that sync). ``do_bench`` flushes L2 before each call and times it alone, so
    the host's latency before a call's first kernel counts in its median; in a loop of calls (a
    training step's layers) the host runs ahead of the GPU and only throughput counts. Together:
    a graphed call is bound by its launch latency (back to back near the GPU's work, below the
    median), by its host work (host ms >= back-to-back ms) or by its GPU work."""
    if calls is None:
        # 20 on CUDA: ~25 launches a training call stay below the GPU's queue of pending launches
        # (~1000), which would otherwise hold the host back to the GPU's pace and hide its own time;
        # CPU: a smoke run of the code path
        calls = 20 if ctx.is_cuda else 2
    fn()
    sync(ctx)
    t0 = time.perf_counter()
    if ctx.is_cuda:
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(calls):
            fn()
        end.record()
        host_s = time.perf_counter() - t0
        end.synchronize()
        gpu_ms = start.elapsed_time(end) / calls
    else:
        for _ in range(calls):
            fn()
        host_s = time.perf_counter() - t0
        gpu_ms = host_s * 1e3 / calls
    return {"back_to_back_ms": gpu_ms, "back_to_back_host_ms": host_s * 1e3 / calls}


def peak_extra_mib(ctx: Ctx, fn: Callable[[], object]) -> Optional[float]:
    """Extra device memory of one call: peak allocated minus allocated before (MiB)."""
    if not ctx.is_cuda:
        return None
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    out = fn()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated()
    del out
    return (peak - base) / 2**20


def first_call(ctx: Ctx, fn: Callable[[], object]) -> float:
    """Seconds of the first call (Triton JIT or torch.compile included)."""
    sync(ctx)
    t0 = time.perf_counter()
    fn()
    sync(ctx)
    return time.perf_counter() - t0


def timed_row(ctx: Ctx, fn: Callable[[], object], extra: Optional[Dict] = None, memory: bool = True) -> Dict:
    row = {"status": "ok", "first_call_s": first_call(ctx, fn)}
    row.update(bench(ctx, fn))
    if memory:
        row["peak_mib"] = peak_extra_mib(ctx, fn)
    if extra:
        row.update(extra)
    return row


def rel_err(out: torch.Tensor, ref: torch.Tensor) -> float:
    """||out - ref|| / ||ref|| in float64; inf when out has NaN/inf (NaN never passes)."""
    a = out.detach().to(torch.float64)
    b = ref.detach().to(torch.float64)
    if a.shape != b.shape:
        return math.inf
    if not bool(torch.isfinite(a).all()):
        return math.inf
    nb = float(torch.linalg.vector_norm(b))
    nd = float(torch.linalg.vector_norm(a - b))
    if nb == 0.0:
        return 0.0 if nd == 0.0 else math.inf
    return nd / nb


def compare_knn(idx_a, masked_a, idx_b, masked_b, q_pose, kv_pose, query_ok=None, max_rows: int = 256) -> Dict:
    """Compare two selections as sets of unmasked neighbours per query.

    A query whose sets differ only by keys at exactly the k-th distance (fp32 d2, the formula
    both sides use) is a tie, not an error. Returns counts and a few examples.
    """
    B, M, K = idx_a.shape
    N = kv_pose.shape[1]
    big = N + 1
    a = torch.where(masked_a.bool(), torch.full_like(idx_a.long(), big), idx_a.long()).sort(-1).values
    b = torch.where(masked_b.bool(), torch.full_like(idx_b.long(), big), idx_b.long()).sort(-1).values
    diff = (a != b).any(-1)
    if query_ok is not None:
        diff = diff & query_ok
    n_q = int(query_ok.sum()) if query_ok is not None else B * M
    rows = diff.nonzero().tolist()
    ties = errors = 0
    examples = []
    for bi, mi in rows[:max_rows]:
        sa = {int(j) for j, mk in zip(idx_a[bi, mi].tolist(), masked_a[bi, mi].tolist()) if not mk}
        sb = {int(j) for j, mk in zip(idx_b[bi, mi].tolist(), masked_b[bi, mi].tolist()) if not mk}

        def d2(js):
            js = torch.tensor(sorted(js), dtype=torch.long, device=kv_pose.device)
            if js.numel() == 0:
                return torch.zeros(0)
            kp = kv_pose[bi, js].detach().float()
            qp = q_pose[bi, mi].detach().float()
            dx = kp[:, 0] - qp[0]
            dy = kp[:, 1] - qp[1]
            return (dx * dx + dy * dy).cpu()

        is_tie = False
        if len(sa) == len(sb) and sa and sb:
            bound_a, bound_b = float(d2(sa).max()), float(d2(sb).max())
            sym = d2(sa ^ sb)
            is_tie = bound_a == bound_b and bool((sym == bound_a).all())
        if is_tie:
            ties += 1
        else:
            errors += 1
            if len(examples) < 3:
                examples.append({"b": bi, "m": mi, "only_a": sorted(sa - sb)[:8], "only_b": sorted(sb - sa)[:8],
                                 "n_a": len(sa), "n_b": len(sb)})
    unchecked = max(0, len(rows) - max_rows)
    errors += unchecked  # rows past max_rows are counted as errors (not examined)
    return {"n_queries": n_q, "n_differ": len(rows), "n_ties": ties, "n_errors": errors,
            "examples": examples, "pass": errors == 0}


# --------------------------------------------------------------------------------------------
# implementations of one forward call
# --------------------------------------------------------------------------------------------
class Call:
    """A case's inputs in one precision variant, with the callables to time."""

    def __init__(self, ctx: Ctx, case: C.Case, v: Variant, scene: Dict, module32, knn_backend: str = "auto"):
        from knarpe_kernels import knn_select

        self.ctx, self.case, self.v = ctx, case, v
        self.sc = C.scene_to(scene, v.input_dtype)
        self.mod_ref = C.module_copy(module32, dtype=v.module_dtype, backend="reference")
        self.mod_tri = C.module_copy(module32, dtype=v.module_dtype, backend="triton")
        self._knn_backend = knn_backend
        self.knn_pre = None
        self._knn_select = knn_select

    # a fresh selection for the pre-knn path (Triton KNN on CUDA)
    def precompute_knn(self):
        s = self.sc
        self.knn_pre = self._knn_select(s["q_pose"], s["kv_pose"], self.case.k, kv_invalid=s["kv_invalid"],
                                        backend=self._knn_backend)
        return self.knn_pre

    def wrap(self, fn, grad: bool = False, cache: bool = True):
        v, dev = self.v, self.ctx.device.type

        def call():
            with contextlib.ExitStack() as st:
                if not grad:
                    st.enter_context(torch.no_grad())
                if v.autocast is not None:
                    st.enter_context(torch.autocast(dev, dtype=v.autocast, cache_enabled=cache))
                return fn()
        return call

    def ref_pure_fn(self, module=None):
        from knarpe_kernels import reference

        mod = module or self.mod_ref
        k = self.case.k

        def pure(q, kv, q_pose, kv_pose, kv_invalid, q_invalid):
            knn = reference.knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid)
            return mod(q, kv, q_pose, kv_pose, knn=knn, q_invalid=q_invalid)
        return pure

    def args6(self):
        s = self.sc
        return s["q"], s["kv"], s["q_pose"], s["kv_pose"], s["kv_invalid"], s["q_invalid"]

    def impl(self, name: str, cache: bool = True):
        s, k = self.sc, self.case.k
        if name == "ref-eager":
            pure, a = self.ref_pure_fn(), self.args6()
            return self.wrap(lambda: pure(*a), cache=cache)
        if name == "ref-eager-pkg":
            return self.wrap(lambda: self.mod_ref(s["q"], s["kv"], s["q_pose"], s["kv_pose"], k,
                                                  kv_invalid=s["kv_invalid"], q_invalid=s["q_invalid"]), cache=cache)
        if name == "triton-fused":
            return self.wrap(lambda: self.mod_tri(s["q"], s["kv"], s["q_pose"], s["kv_pose"], k,
                                                  kv_invalid=s["kv_invalid"], q_invalid=s["q_invalid"]), cache=cache)
        if name == "triton-module-graphs":
            from knarpe_kernels.graphed import ModuleGraphs

            mod = C.module_copy(self.mod_tri)
            mod.cuda_graphs = ModuleGraphs()
            self.mod_graphs = mod
            return self.wrap(lambda: mod(s["q"], s["kv"], s["q_pose"], s["kv_pose"], k,
                                         kv_invalid=s["kv_invalid"], q_invalid=s["q_invalid"]), cache=cache)
        if name == "triton-preknn":
            knn = self.knn_pre if self.knn_pre is not None else self.precompute_knn()
            return self.wrap(lambda: self.mod_tri(s["q"], s["kv"], s["q_pose"], s["kv_pose"], knn=knn,
                                                  q_invalid=s["q_invalid"]), cache=cache)
        raise KeyError(name)


def triton_usable(ctx: Ctx, case: C.Case) -> Optional[str]:
    """None if the Triton backend can be tried here, else why not (CPU smoke limits)."""
    try:
        import triton  # noqa: F401
    except Exception as exc:  # noqa: BLE001
        return f"triton not importable: {err_str(exc, 200)}"
    if ctx.is_cuda:
        return None
    if not ctx.interp:
        return "CPU without TRITON_INTERPRET=1"
    if case.B * case.M * case.k > ctx.args.interp_max_pairs:  # programs x neighbours (G shares a program)
        return f"shape too large for the interpreter smoke run (B*M*k > {ctx.args.interp_max_pairs})"
    return None


def case_variant_pairs(spec: str) -> List[Tuple[str, str]]:
    """``"case:variant,..."`` (--compile-cases, --compile-bwd-cases) as (case name, variant name)
    pairs; items without a colon are skipped, spaces around an item ignored."""
    return [tuple(p.strip().rsplit(":", 1)) for p in spec.split(",") if ":" in p]


def compile_plan(ctx: Ctx, cases: List[C.Case]) -> set:
    """(case name, variant name) pairs whose reference is timed under torch.compile."""
    if ctx.args.no_compile:
        return set()
    spec = ctx.args.compile_cases
    if spec:
        if spec == "all":
            pairs = [(c.name, v.name) for c in cases if c.headline for v in ctx.variants()]
        else:
            pairs = case_variant_pairs(spec)
    elif not ctx.is_cuda:
        pairs = [(cases[0].name, "fp32")] if cases else []
    else:
        pairs = [("anchor-to-all B=1", "bf16-autocast"), ("intra-map B=1", "fp32"),
                 ("intra-map B=1", "bf16-autocast"), ("anchor-to-all B=1", "fp32")]
    names = {c.name for c in cases}
    pairs = [p for p in pairs if p[0] in names]
    return set(pairs[: ctx.args.max_compiled])


def case_seed(ctx: Ctx, case: C.Case, salt: int = 0) -> int:
    """A seed per case (stable across processes, unlike hash())."""
    return (ctx.args.seed * 1000003 + zlib.crc32(case.name.encode()) + salt) % (2**31)


def case_fields(case: C.Case, B: Optional[int] = None) -> Dict:
    return {"case": case.name, "B": B or case.B, "M": case.M, "N": case.N, "k": case.k, "G": case.G, "D": case.D,
            "H": case.H, "d_rpe": case.d_rpe, "series": case.series, "headline": case.headline}


def tf32_state(on: bool):
    @contextlib.contextmanager
    def cm():
        old_mm = torch.backends.cuda.matmul.allow_tf32
        old_cudnn = torch.backends.cudnn.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = on
        torch.backends.cudnn.allow_tf32 = on
        try:
            yield
        finally:
            torch.backends.cuda.matmul.allow_tf32 = old_mm
            torch.backends.cudnn.allow_tf32 = old_cudnn
    return cm()


# --------------------------------------------------------------------------------------------
# the forward phase
# --------------------------------------------------------------------------------------------
def run_forward(ctx: Ctx) -> None:
    res = ctx.results("forward")
    cases = C.select_cases(ctx.quick, ctx.device.type, include_series=not ctx.args.no_series)
    if ctx.args.cases:
        cases, unmatched = C.pick_cases(cases, ctx.args.cases)
        if unmatched:
            ctx.log(f"forward: --cases names no case of this phase: {unmatched}")
    compiled = compile_plan(ctx, cases)
    ctx.log(f"forward: {len(cases)} cases, compile {sorted(compiled) or 'none'}")
    for case in cases:
        for v in ctx.variants(case.headline):
            if ctx.remaining() < 2:
                break
            _forward_group(ctx, res, case, v, compiled)
    ctx.log("forward: done")


def _forward_group(ctx: Ctx, res: Results, case: C.Case, v: Variant, compiled: set) -> None:
    base = {**case_fields(case), "variant": v.name}
    floor_key = f"floor|{case.name}|{v.name}"
    if not ctx.state.is_done(floor_key):
        w = C.work(case, v.compute_bytes, v.input_bytes)
        res.add({**base, "kind": "floor", **w, **C.floor_ms(w, ctx.ceilings, v.mm_key)})
        ctx.state.finish(floor_key)

    impls = ["ref-eager"]
    if case.headline and ctx.is_cuda and v.name in ("fp32", "bf16-autocast"):
        impls.append("ref-eager-pkg")
    if (case.name, v.name) in compiled:
        impls.append("ref-compiled")
    impls += ["triton-fused", "triton-preknn"]
    if case.headline and ctx.is_cuda and v.name in ("fp32", "bf16-autocast") and not ctx.args.no_graph:
        impls += ["ref-graph", "triton-graph", "triton-module-graphs"]
    todo = [i for i in impls if not ctx.state.is_done(f"forward|{case.name}|{v.name}|{i}")]
    if not todo:
        return
    setup = {}

    def get_call():
        if "call" not in setup:
            scene = C.make_scene(case, ctx.device, seed=case_seed(ctx, case))
            module = C.make_module(case, ctx.device, seed=ctx.args.seed)
            setup["call"] = Call(ctx, case, v, scene, module,
                                 knn_backend="triton" if (not ctx.is_cuda and ctx.interp) else "auto")
        return setup["call"]

    with tf32_state(v.tf32):
        for impl in todo:
            why = triton_usable(ctx, case) if impl.startswith("triton") else None
            row_base = {**base, "kind": "forward", "impl": impl}
            if why and impl.startswith("triton"):
                ctx.item(f"{case.name}|{v.name}|{impl}", "forward", row_base,
                         lambda why=why: {"status": "skipped", "error": why})
                continue
            timeout = ctx.args.compile_timeout if impl == "ref-compiled" else ctx.args.item_timeout
            ctx.log(f"forward {case.name} [{case.shape_str()}] {v.name} {impl}")
            r = ctx.item(f"{case.name}|{v.name}|{impl}", "forward", row_base,
                         lambda impl=impl: _forward_impl(ctx, get_call(), impl), timeout_s=timeout)
            if isinstance(r, dict) and r.get("ms") is not None:
                ctx.log(f"    {r['ms']:.3f} ms" + (f", {r['peak_mib']:.0f} MiB" if r.get("peak_mib") is not None else "")
                        + (f", compile {r['compile_s']:.1f} s" if r.get("compile_s") else ""))
                log_kernel_line(ctx, r)
    setup.clear()
    cleanup(ctx)


def _forward_impl(ctx: Ctx, call: Call, impl: str) -> Dict:
    if impl == "ref-compiled":
        return _forward_compiled(ctx, call)
    if impl in ("triton-graph", "ref-graph"):
        return _forward_graph(ctx, call, "triton-fused" if impl == "triton-graph" else "ref-eager-pkg")
    extra = {}
    if impl.startswith("triton"):
        extra["backend"] = "triton"
    if impl == "triton-preknn":
        call.precompute_knn()
    if impl == "triton-module-graphs":
        return _forward_module_graphs(ctx, call, extra)
    fn = call.impl(impl)
    return timed_row(ctx, fn, extra)


def _forward_module_graphs(ctx: Ctx, call: Call, extra: Dict) -> Dict:
    """The module's own graphs: the first call runs eagerly, the second captures (both timed
    as ``first_call_s`` / ``capture_s``), the timed calls replay. ``graph_reserved_mib``: the
    growth of reserved memory over the two calls, from an emptied cache (the capture empties it
    again: what stays is the graph's pool and its static buffers). ``peak_mib`` is a replay's: the copies
    in and out, not the pool reserved at capture."""
    fn = call.impl("triton-module-graphs")
    row = {**module_graphs_timings(ctx, fn), **extra}
    row["graph_counts"] = dict(call.mod_graphs.cuda_graphs.counts)
    return row


def module_graphs_timings(ctx: Ctx, fn: Callable[[], object]) -> Dict:
    """A call on a module with its own graphs, from its first sighting: the eager first call and
    the capturing second (``first_call_s`` / ``capture_s``), the reserved memory they add from an
    emptied cache (``graph_reserved_mib``: the graphs' pool and static buffers; the capture empties
    the cache too, as torch.cuda.graph does), then the replays: median, back to back, and a
    replay's peak (``peak_mib``: copies in and out, not the pool)."""
    sync(ctx)
    torch.cuda.empty_cache()
    reserved = torch.cuda.memory_reserved()
    row = {"status": "ok", "first_call_s": first_call(ctx, fn), "capture_s": first_call(ctx, fn)}
    row["graph_reserved_mib"] = (torch.cuda.memory_reserved() - reserved) / 2**20
    row.update(bench(ctx, fn))
    row.update(back_to_back(ctx, fn))
    row["peak_mib"] = peak_extra_mib(ctx, fn)
    return row


def _forward_compiled(ctx: Ctx, call: Call) -> Dict:
    import torch._dynamo

    torch._dynamo.reset()
    try:
        from torch._dynamo.utils import counters

        counters.clear()
    except Exception:  # noqa: BLE001
        pass
    pure = call.ref_pure_fn()
    compiled = torch.compile(pure, dynamic=False)
    a = call.args6()
    fn = call.wrap(lambda: compiled(*a))
    t0 = time.perf_counter()
    fn()
    sync(ctx)
    compile_s = time.perf_counter() - t0
    row = {"status": "ok", "compile_s": compile_s}
    row.update(bench(ctx, fn))
    row["peak_mib"] = peak_extra_mib(ctx, fn)
    try:  # how many graphs / breaks (best effort)
        from torch._dynamo.utils import counters

        row["graph_breaks"] = int(sum(counters["graph_break"].values()))
    except Exception:  # noqa: BLE001
        pass
    torch._dynamo.reset()
    return row


def capture_graph(fn: Callable[[], object], warmup: int = 3) -> "torch.cuda.CUDAGraph":
    """``fn`` captured as a CUDA graph after ``warmup`` calls on a side stream (compilation,
    autotuning and allocations happen there, not in the capture: both run under
    ``knarpe_kernels.graph_mode``, so they launch the same kernels); replayed once before it is
    returned.

    As ``hptr.graphs`` captures: the KNARPE weight-derived tensors are pinned, not recomputed in
    the graph; ``graph.refresh_and_replay`` is the replay a user makes (pins refreshed first)."""
    from knarpe_kernels.derived import DerivedPins, pinned_for_capture
    from knarpe_kernels.dispatch import gc_paused, graph_mode

    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream), graph_mode():  # the capture's launch plans, compiled here
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream().wait_stream(stream)
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    pins = DerivedPins()
    with gc_paused(), graph_mode(), pinned_for_capture(pins), torch.cuda.graph(graph):
        graph.static_output = fn()  # kept with the graph, whose pool holds its memory
    graph.derived_pins = pins

    def refresh_and_replay():
        pins.refresh()
        graph.replay()

    graph.refresh_and_replay = refresh_and_replay
    graph.replay()
    torch.cuda.synchronize()
    return graph


def _forward_graph(ctx: Ctx, call: Call, impl: str = "triton-fused") -> Dict:
    graph = capture_graph(call.impl(impl, cache=False))
    row = {"status": "ok", "backend": "triton" if impl.startswith("triton") else "reference",
           "derived_pins": len(graph.derived_pins)}
    row.update(bench(ctx, graph.refresh_and_replay))
    row.update(back_to_back(ctx, graph.refresh_and_replay))
    row.update(kernel_profile(ctx, graph.refresh_and_replay))
    return row


def device_us(event) -> float:
    return float(getattr(event, "device_time_total", 0.0) or 0.0)


def top_kernels(kernels, n: int = 25) -> List[Dict]:
    """The kernels that take the most device time, by name: where a call's time goes."""
    by_name: Dict[str, List[float]] = {}
    for e in kernels:
        by_name.setdefault(e.name, []).append(device_us(e))
    ranked = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:n]
    return [{"name": name[:120], "calls": len(us), "us": round(sum(us), 1)} for name, us in ranked]


def kernel_profile(ctx, fn: Callable[[], object], n: int = 12, prefix: str = "") -> Dict:
    """The CUDA kernels of one call of ``fn`` (torch.profiler; a graph replay's kernels show too):
    ``kernels`` (count), ``kernel_us`` (their summed device time: the graph's time less its gaps)
    and ``top_kernels``, where a row's time goes, each key after ``prefix``. ``ctx``: a Ctx, or
    anything with ``is_cuda``. CUDA only; a profiler failure costs these fields only
    (``kernels_error``)."""
    if not ctx.is_cuda:
        return {}
    from torch.profiler import ProfilerActivity, profile

    try:
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            fn()
            torch.cuda.synchronize()
        kernels = [e for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA
                   and not e.name.startswith(("Memcpy", "Memset", "[memory]"))]
    except Exception as exc:  # noqa: BLE001 - a profiler failure costs these fields only
        return {f"{prefix}kernels_error": err_str(exc)}
    return {f"{prefix}kernels": len(kernels), f"{prefix}kernel_us": round(sum(device_us(e) for e in kernels), 1),
            f"{prefix}top_kernels": top_kernels(kernels, n)}


def kernel_line(row: Dict, n: int = 6) -> Optional[str]:
    """One log line of a row's kernel profile (``kernel_profile``), or None without one."""
    if not isinstance(row, dict) or not row.get("top_kernels"):
        return None
    top = "; ".join(f"{k['name'][:48]} x{k['calls']} {k['us']:.1f}" for k in row["top_kernels"][:n])
    return f"    kernels {row['kernels']}, {row['kernel_us']:.1f} us: {top}"


def log_kernel_line(ctx, row: Dict) -> None:
    """Log ``kernel_line(row)`` where the row has a kernel profile."""
    line = kernel_line(row)
    if line:
        ctx.log(line)


# --------------------------------------------------------------------------------------------
# the KNN phase: the selection kernel alone vs dense distances + torch.topk
# --------------------------------------------------------------------------------------------
def dense_topk_chunked(q_pose, kv_pose, k, kv_invalid=None, chunk_elems: int = 1 << 26):
    """reference.knn_select over chunks of queries (its [B, chunk, N] temporaries stay small)."""
    from knarpe_kernels import reference

    B, M = q_pose.shape[:2]
    N = kv_pose.shape[1]
    rows = max(1, chunk_elems // max(1, B * N))
    if rows >= M:
        return reference.knn_select(q_pose, kv_pose, k, kv_invalid=kv_invalid)
    parts = [reference.knn_select(q_pose[:, s:s + rows], kv_pose, k, kv_invalid=kv_invalid) for s in range(0, M, rows)]
    return torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1)


def knn_shapes(ctx: Ctx):
    """(label, Case) for every case's own shape and the token grid (self-KNN of T map tokens)."""
    out, seen = [], set()
    for case in C.select_cases(ctx.quick, ctx.device.type, include_series=False):
        key = (case.B, case.M, case.N, case.k, case.q_kind)
        if key not in seen:
            seen.add(key)
            out.append((case.name, case))
    grid = C.KNN_GRID if ctx.is_cuda else C.tiny_knn_grid()
    for T, k in grid:
        c = C.Case(f"self-knn {T} k={k}", 1, T, T, k, 1, q_kind="self", n_map=T, headline=False)
        out.append((c.name, c))
    return out


def run_knn(ctx: Ctx) -> None:
    from knarpe_kernels import reference

    ctx.results("knn")  # the file exists from the start
    shapes = knn_shapes(ctx)
    ctx.log(f"knn: {len(shapes)} shapes")
    for label, case in shapes:
        if ctx.remaining() < 2:
            break
        base = {"kind": "knn", **case_fields(case)}
        setup = {}

        def scene():
            if "sc" not in setup:
                setup["sc"] = C.make_scene(case, ctx.device, seed=case_seed(ctx, case, 7))
            return setup["sc"]

        impls = ["triton", "dense-topk", "dense-topk-chunked"]
        dense_elems = case.B * case.M * case.N
        for impl in impls:
            if impl == "dense-topk-chunked" and dense_elems <= (1 << 26):
                continue  # identical to dense-topk at this size
            if impl == "triton":
                why = triton_usable(ctx, case)
                if why:
                    ctx.item(f"{label}|{impl}", "knn", {**base, "impl": impl}, lambda why=why: {"status": "skipped", "error": why})
                    continue

            def run(impl=impl):
                sc = scene()
                qp, kp, kvi = sc["q_pose"], sc["kv_pose"], sc["kv_invalid"]
                if impl == "triton":
                    from knarpe_kernels.triton.knn import knn_select_triton
                    fn = lambda: knn_select_triton(qp, kp, case.k, kv_invalid=kvi)  # noqa: E731
                elif impl == "dense-topk":
                    fn = lambda: reference.knn_select(qp, kp, case.k, kv_invalid=kvi)  # noqa: E731
                else:
                    fn = lambda: dense_topk_chunked(qp, kp, case.k, kv_invalid=kvi)  # noqa: E731
                row = timed_row(ctx, fn)
                row["gpairs_per_s"] = case.B * case.M * case.N / (row["ms"] * 1e-3) / 1e9
                sel = fn()
                if impl == "triton":
                    setup["tri"] = sel
                elif "tri" in setup and "checked" not in setup:
                    cmp = compare_knn(setup["tri"][0], setup["tri"][1], sel[0], sel[1], qp, kp)
                    row["agree_with_triton"] = cmp
                    setup["checked"] = True
                return row

            ctx.log(f"knn {label} [{case.shape_str()}] {impl}")
            r = ctx.item(f"{label}|{impl}", "knn", {**base, "impl": impl}, run, timeout_s=ctx.args.item_timeout)
            if isinstance(r, dict) and r.get("ms") is not None:
                ok = r.get("agree_with_triton", {}).get("pass", "-") if r.get("agree_with_triton") else "-"
                ctx.log(f"    {r['ms']:.3f} ms, {r.get('peak_mib') or 0:.0f} MiB, sets agree: {ok}")
        setup.clear()
        cleanup(ctx)
    ctx.log("knn: done")


if __name__ == "__main__":
    from benchmarks.gpu_check import main

    argv = sys.argv[1:]
    if "--only" not in argv:
        argv += ["--only", "forward,knn"]
    sys.exit(main(argv))
