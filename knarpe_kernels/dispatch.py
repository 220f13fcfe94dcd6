"""Which backend runs a call, and why the others cannot.

One place decides, per call, from the device, the dtype (autocast included), the shapes and
what is installed. Every backend answers ``why_not(call)`` with ``None`` (it can run) or a
sentence saying why not; ``auto`` takes the first that can in the order triton, native,
reference. The choice and the refusals are logged at debug level on the ``knarpe_kernels``
logger (set ``KNARPE_LOG=debug`` to print them) and returned by :func:`explain_backend`.
Nothing here touches CUDA at import time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import importlib.util
import logging
import os
import threading
from typing import Dict, Iterator, Optional

import torch

logger = logging.getLogger("knarpe_kernels")
if os.environ.get("KNARPE_LOG"):
    logger.setLevel(os.environ["KNARPE_LOG"].upper())
    if not logger.handlers:
        _handler = logging.StreamHandler()
        _handler.setFormatter(logging.Formatter("[knarpe] %(message)s"))
        logger.addHandler(_handler)

BACKENDS = ("triton", "native", "reference")
TRITON_D_HEADS = (16, 32, 64, 128)
TRITON_MAX_D_RPE = 512
TRITON_MAX_K = 1024
TRITON_DTYPES = (torch.float32, torch.bfloat16, torch.float16, torch.float64)


@dataclasses.dataclass(frozen=True)
class Call:
    """What the dispatcher needs to know about one call (host metadata only)."""

    device: torch.device
    dtype: torch.dtype  # the compute dtype: the autocast dtype when autocast is on
    d_head: int
    d_rpe: int
    k: int
    groups: int = 1
    needs_grad: bool = False


@dataclasses.dataclass
class BackendChoice:
    requested: str
    chosen: str
    refused: Dict[str, str]  # backend -> why it cannot run this call

    def __str__(self) -> str:
        lines = [f"backend {self.chosen!r} (requested {self.requested!r})"]
        lines += [f"  {name}: not used: {why}" for name, why in self.refused.items()]
        return "\n".join(lines)


def autocast_on(device_type: str) -> bool:
    """torch.is_autocast_enabled, false (not an error) for devices autocast does not know."""
    return _autocast_available(device_type) and torch.is_autocast_enabled(device_type)


def compute_dtype(t: torch.Tensor) -> torch.dtype:
    """The dtype the op computes in: autocast's when it is enabled for the tensor's device."""
    device_type = t.device.type
    if t.is_floating_point() and autocast_on(device_type):
        return torch.get_autocast_dtype(device_type)
    return t.dtype


def _constant_when_traced(fn):
    """``torch.compiler.assume_constant_result`` without importing torch._dynamo (which imports
    triton): Dynamo calls ``fn`` once at trace time and bakes the answer into the graph."""
    fn._dynamo_marked_constant = True
    return fn


@_constant_when_traced
def _autocast_available(device_type: str) -> bool:
    """torch.amp.is_autocast_available, a constant of the process. Dynamo in torch 2.11 cannot
    trace torch._C._is_autocast_available (later versions fold it to a constant); marked
    constant, every version calls it once at trace time and bakes the answer into the graph."""
    return torch.amp.is_autocast_available(device_type)


# Answers that cannot change while the process runs are looked up once, at the first call (never
# at import), so that traced code (torch.compile, torch.export) finds a plain constant.
_FOUND: Dict[str, bool] = {}


def _module_found(name: str) -> bool:
    if name not in _FOUND:
        _FOUND[name] = importlib.util.find_spec(name) is not None
    return _FOUND[name]


@_constant_when_traced
def triton_available() -> Optional[str]:
    if not _module_found("triton"):
        return "triton is not installed (pip install triton; on CPU it runs through its interpreter)"
    return None


_GRAPH_MODE = threading.local()


@contextlib.contextmanager
def graph_mode(enabled: bool = True) -> Iterator[None]:
    """Calls inside run the launch plans meant for CUDA graphs: neighbour lists split over
    several programs where a call has few queries (``triton.attention_fwd.split_count``), whose
    extra merge launch costs host time in eager calls but nothing at replay.

    Enter it around both the warm-up runs and the capture (``hptr.graphs`` does): the warm-up then
    compiles and autotunes exactly the kernels the capture records, so nothing is compiled,
    loaded or timed while the stream captures (a module load or an autotuner's synchronisation
    there can invalidate the capture). Without it a capture runs the eager plan, the same kernels as
    the eager warm-up. Thread-local; results equal the eager ones to rounding (the split lists
    are merged by log-sum-exp).
    """
    before = getattr(_GRAPH_MODE, "on", False)
    _GRAPH_MODE.on = bool(enabled)
    try:
        yield
    finally:
        _GRAPH_MODE.on = before


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Collect Python's reference cycles now, then keep the cyclic collector off until the block
    ends. Wrap a CUDA-graph capture in it (``hptr.graphs`` does): torch's ``torch.cuda.graph`` no
    longer collects before a capture, so a dead cycle that holds an earlier graph, its memory pool
    or its events (a graph object referenced by its own replay closure, say) can be destroyed by a
    collection that happens to run in the middle of the capture, and CUDA calls made from a
    finaliser there can invalidate it. (Session 34, H100: one layer capture, made after a dozen
    others in one process, was invalidated; alone it passed every retry. A collection
    mid-capture is the likeliest cause found, not a confirmed one.) The collection costs
    milliseconds to tens of milliseconds, once per capture. Nests; restores the collector's
    state on exit."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def graph_mode_on() -> bool:
    """Whether this thread is inside :func:`graph_mode`."""
    return getattr(_GRAPH_MODE, "on", False)


def may_keep_tensors(device) -> bool:
    """Whether a tensor made now may be kept for later calls: not while torch.compile / export
    traces (it would be a tracing artefact) nor while a CUDA graph captures (it would live in
    the graph's pool, and the graph must recompute it at replay)."""
    if torch.compiler.is_compiling():
        return False
    kind = device.type if isinstance(device, torch.device) else torch.device(device).type
    return not (kind == "cuda" and torch.cuda.is_current_stream_capturing())


@_constant_when_traced
def autotune_on() -> bool:
    """False when KNARPE_AUTOTUNE=0: the kernels launch one fixed, verified config per shape
    instead of timing every config at their first call (faster start: GPU test runs, short
    jobs). Read at each call, like TRITON_INTERPRET."""
    return os.environ.get("KNARPE_AUTOTUNE", "1") != "0"


@_constant_when_traced
def interpreter_on() -> bool:
    """TRITON_INTERPRET=1, read at each eager call; a traced call (compile/export) reads it once
    at trace time and keeps the answer as a constant."""
    return os.environ.get("TRITON_INTERPRET") == "1"


def _why_not_triton(call: Call, requested: str) -> Optional[str]:
    reason = triton_available()
    if reason:
        return reason
    if call.device.type == "cpu":
        if requested != "triton":
            return ("CPU tensors: Triton runs on the CPU only through its (slow) interpreter, which "
                    "'auto' never picks; ask backend='triton' with TRITON_INTERPRET=1")
        if not interpreter_on():
            return "CPU tensors need the Triton interpreter: set TRITON_INTERPRET=1 before the call"
    elif call.device.type != "cuda":
        return f"device {call.device.type!r} is not supported by the Triton kernels (CUDA only)"
    if call.dtype not in TRITON_DTYPES:
        return f"dtype {call.dtype} is not supported (float32, bfloat16, float16, float64)"
    if call.dtype == torch.float64 and call.device.type == "cuda":
        # Triton 3.6 cannot compile these float64 dots for sm_90 ("fp64 don't support largeK MMA")
        return "float64 runs only through the interpreter (Triton cannot compile its fp64 dots for the GPU)"
    if call.d_head not in TRITON_D_HEADS:
        return f"d_head = {call.d_head} is not supported (d_head must be one of {TRITON_D_HEADS})"
    if call.d_rpe % 8 or call.d_rpe > TRITON_MAX_D_RPE:
        return f"d_rpe = {call.d_rpe} is not supported (a multiple of 8 up to {TRITON_MAX_D_RPE})"
    if call.k > TRITON_MAX_K:
        return f"k = {call.k} is larger than the kernels' {TRITON_MAX_K}"
    if call.needs_grad and not _triton_backward_built():
        return "the fused backward is not built yet: gradients need backend='reference'"
    return None


@_constant_when_traced
def _triton_backward_built() -> bool:
    return _module_found("knarpe_kernels.triton.attention_bwd")


def _why_not_native(call: Call, requested: str) -> Optional[str]:
    from . import native

    return native.why_not(call)


def _why_not_reference(call: Call, requested: str) -> Optional[str]:
    return None


_WHY_NOT = {"triton": _why_not_triton, "native": _why_not_native, "reference": _why_not_reference}


def choose_backend(call: Call, requested: str = "auto") -> BackendChoice:
    if requested != "auto" and requested not in BACKENDS:
        raise ValueError(f"backend must be 'auto' or one of {BACKENDS}, got {requested!r}")
    candidates = BACKENDS if requested == "auto" else (requested,)
    refused: Dict[str, str] = {}
    for name in candidates:
        why = _WHY_NOT[name](call, requested)
        if why is None:
            choice = BackendChoice(requested, name, refused)
            if not torch.compiler.is_compiling() and logger.isEnabledFor(logging.DEBUG):
                logger.debug("%s for %s", choice, call)
            return choice
        refused[name] = why
    raise RuntimeError(f"backend {requested!r} cannot run this call: {refused[requested]}")


def explain_backend(q: torch.Tensor, module=None, *, k: int = 1, d_model: Optional[int] = None,
                    n_head: Optional[int] = None, d_rpe: Optional[int] = None, backend: Optional[str] = None,
                    needs_grad: Optional[bool] = None) -> BackendChoice:
    """Which backend a call with query tensor ``q`` would run on, and why the others would not.

    Give either the ``KnarpeAttention`` module or ``d_model``/``n_head``/``d_rpe``.
    """
    if module is not None:
        d_model, n_head, d_rpe = module.d_model, module.n_head, module.d_rpe
        backend = backend or module.backend
        if needs_grad is None:
            needs_grad = torch.is_grad_enabled() and any(p.requires_grad for p in module.parameters())
    if d_model is None or n_head is None:
        raise ValueError("explain_backend needs the module or d_model and n_head")
    call = Call(device=q.device, dtype=compute_dtype(q), d_head=d_model // n_head, d_rpe=d_rpe or d_model,
                k=k, groups=q.shape[2] if q.dim() == 4 else 1,
                needs_grad=bool(needs_grad) if needs_grad is not None else torch.is_grad_enabled() and q.requires_grad)
    return choose_backend(call, backend or "auto")
