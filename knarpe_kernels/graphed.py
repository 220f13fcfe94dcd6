"""CUDA graphs of a module's inference calls, captured and replayed by the module itself.

    attn = KnarpeAttention(256, 4, cuda_graphs=True).cuda().eval()
    with torch.no_grad():
        out = attn(q, kv, q_pose, kv_pose, 36)   # 1st call of this signature: eager
        out = attn(q, kv, q_pose, kv_pose, 36)   # 2nd: captured, then replayed from now on

Why: an eager KNARPE call is bound by the host, not the GPU. On session 41's H100 an intra-map
inference call (B = 1) enqueued 0.73 ms of host work (Python, ~8 launches, the checks) for
0.12 ms of kernels; replayed from a CUDA graph the same call costs one launch. A streaming
application calls the same layer with the same shapes every frame, which is what a graph needs.

What a call does with ``cuda_graphs=True``:

* It is *graphable* when it runs without autograd (``torch.no_grad`` or ``inference_mode``), on
  CUDA tensors, outside any CUDA-graph capture (and ``graph_mode``, which ``hptr.graphs`` and
  other captures run their warm-ups in) and any torch.compile trace, and without dropout
  (``eval()`` or ``dropout=0``). Any other call runs eagerly, as without the option
  (:func:`why_not_graphed` says why).
* Its *signature* is everything a graph freezes: every tensor argument's shape, strides, dtype
  and device, which arguments are the same tensor (``q is kv``: self-attention projects once),
  the non-tensor arguments (``k``, a float ``dist_limit``, ``return_knn``), the autocast state,
  the TF32 setting, and each parameter's storage and dtype.
* The first ``capture_after - 1`` calls of a signature run eagerly (one-off shapes are never
  captured); the next one warms up on a side stream and captures (what ``hptr.graphs.capture``
  does for one call), and every later call copies its tensors into the graph's static inputs,
  replays, and returns **copies** of the outputs (the caller may keep them; the next call does
  not overwrite them).
* At most ``max_graphs`` signatures keep a graph (the least recently used one goes first, and its
  memory with it); :meth:`InferenceGraphs.clear` drops all of them.

What a replay still sees: in-place updates of the parameters (``load_state_dict``, an optimizer
step, ``copy_``): the graph reads their storage, and the weight-derived tensors it pins are
recomputed first (``knarpe_kernels.derived``). A parameter replaced or moved (``.to()``) changes
the signature: the next calls capture anew. Environment settings read at capture (``KNARPE_*``
variables) are frozen into the graph. Not for concurrent calls from several threads or streams
on one module: one graph has one set of static inputs.
"""

from __future__ import annotations

import collections
import contextlib
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import torch
import torch.utils._pytree as pytree
from torch import Tensor

from .derived import DerivedPins, pinned_for_capture
from .dispatch import gc_paused, graph_mode, graph_mode_on


@contextlib.contextmanager
def capture_context(autocast_dtype: Optional[torch.dtype], pins: Optional[DerivedPins] = None) -> Iterator[None]:
    """What inference warm-up runs and their capture run in: no_grad, the kernels' graph launch
    plans (``graph_mode``: warm-up and capture launch the same kernels), the caller's autocast
    policy with the weight-cast cache off (cached casts would live outside the graph's pool and be
    freed when the caller's autocast context exits), and the weight-derived tensors pinned."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(graph_mode())
        stack.enter_context(torch.no_grad())
        if autocast_dtype is not None:
            stack.enter_context(torch.autocast("cuda", dtype=autocast_dtype, cache_enabled=False))
        if pins is not None:
            stack.enter_context(pinned_for_capture(pins))
        yield


class CudaGraphRunner:
    """Side-stream warm-up, capture, replay (``torch.cuda.CUDAGraph``); CPU tests replace it."""

    def __init__(self, device: torch.device, warmup: int, pool=None) -> None:
        self.device, self.warmup, self.pool_handle = device, warmup, pool
        self.graph: Optional[torch.cuda.CUDAGraph] = None

    def capture(self, run: Callable[[], Any], context: Callable[[], Any]) -> Any:
        with torch.cuda.device(self.device):
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side), context():
                for _ in range(self.warmup):
                    run()
            torch.cuda.current_stream().wait_stream(side)
            torch.cuda.synchronize()
            graph = torch.cuda.CUDAGraph()
            with gc_paused(), torch.cuda.graph(graph, pool=self.pool_handle), context():
                out = run()
            self.graph = graph
            return out

    def replay(self) -> None:
        self.graph.replay()

    def pool(self):
        return self.graph.pool()


def new_runner(device: torch.device, warmup: int) -> CudaGraphRunner:
    return CudaGraphRunner(device, warmup)


def capturable_device(device: torch.device) -> Optional[str]:
    """None when work on ``device`` can be captured now, else why not (CPU tests replace it)."""
    if device.type != "cuda":
        return f"the inputs are on {device}: CUDA graphs capture CUDA work only"
    if torch.cuda.is_current_stream_capturing():
        return "a CUDA graph capture is in progress: the call becomes part of it"
    return None


def why_not_graphed(device: torch.device, training_dropout: bool) -> Optional[str]:
    """None when a call on ``device`` may replay a graph now, else why it runs eagerly."""
    why = capturable_device(device)
    if why is not None:
        return why
    if torch.is_grad_enabled():
        return "autograd is on: graphs are for inference (torch.no_grad or torch.inference_mode)"
    if training_dropout:
        return "the module is in training mode with dropout > 0: call eval() first"
    if torch.compiler.is_compiling():
        return "torch.compile is tracing the call: the compiled graph decides"
    if graph_mode_on():
        return "inside knarpe_kernels.graph_mode: the caller warms up or captures a graph of its own"
    return None


def _signature(tensors: Sequence[Optional[Tensor]], constants: Tuple) -> Tuple:
    ids = [None if t is None else id(t) for t in tensors]
    layout = tuple(None if t is None else (t.shape, t.stride(), t.dtype, t.device) for t in tensors)
    aliases = tuple(None if i is None else ids.index(i) for i in ids)
    autocast = (torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None)
    return layout, aliases, constants, autocast, torch.backends.cuda.matmul.allow_tf32


class GraphedCall:
    """One signature's graph: static inputs (aliases kept: ``q is kv`` stays so), the captured
    outputs, the pinned weight-derived tensors."""

    def __init__(self, run: Callable[..., Any], tensors: Sequence[Optional[Tensor]], warmup: int) -> None:
        self.autocast_dtype = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None
        device = next(t.device for t in tensors if t is not None)
        statics: List[Optional[Tensor]] = []
        self.copy_slots: List[int] = []  # the first occurrence of each distinct tensor
        firsts: Dict[int, int] = {}
        with torch.inference_mode(False), torch.no_grad():  # normal tensors: copied into anywhere
            for i, t in enumerate(tensors):
                if t is None:
                    statics.append(None)
                elif id(t) in firsts:
                    statics.append(statics[firsts[id(t)]])
                else:
                    firsts[id(t)] = i
                    self.copy_slots.append(i)
                    buf = torch.empty_like(t, memory_format=torch.preserve_format)
                    buf.copy_(t)
                    statics.append(buf)
        self.static_inputs = statics
        self.pins = DerivedPins()
        self.runner = new_runner(device, warmup)
        try:
            out = self.runner.capture(lambda: run(*statics), lambda: capture_context(self.autocast_dtype, self.pins))
        except Exception as exc:  # noqa: BLE001 - re-raised with what to do
            raise RuntimeError(
                f"capturing this inference call in a CUDA graph failed ({type(exc).__name__}: {exc}); its eager "
                f"calls ran. Construct the module with cuda_graphs=False to keep every call eager, and please "
                f"report the shapes") from exc
        self._out_leaves, self._out_spec = pytree.tree_flatten(out)
        self.runner.replay()  # the static outputs hold this call's result

    def result(self):
        return pytree.tree_unflatten([t.clone() if isinstance(t, Tensor) else t for t in self._out_leaves],
                                     self._out_spec)

    def __call__(self, tensors: Sequence[Optional[Tensor]]):
        statics = self.static_inputs
        for i in self.copy_slots:
            statics[i].copy_(tensors[i])
        self.pins.refresh()
        self.runner.replay()
        return self.result()


class InferenceGraphs:
    """A module's graphs, by signature (see the module docstring). ``counts`` says what the calls
    did: ``eager`` (signature not seen often enough yet), ``captures``, ``replays``, ``evictions``."""

    def __init__(self, max_graphs: int = 4, capture_after: int = 2, warmup: int = 2) -> None:
        for name, value, low in (("max_graphs", max_graphs, 1), ("capture_after", capture_after, 1),
                                 ("warmup", warmup, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        self.max_graphs, self.capture_after, self.warmup = max_graphs, capture_after, warmup
        self._graphs: "collections.OrderedDict[Tuple, GraphedCall]" = collections.OrderedDict()
        self._seen: "collections.OrderedDict[Tuple, int]" = collections.OrderedDict()
        self.counts = {"eager": 0, "captures": 0, "replays": 0, "evictions": 0}

    def __len__(self) -> int:
        return len(self._graphs)

    def __deepcopy__(self, memo) -> "InferenceGraphs":  # a copied module starts with no graphs
        return InferenceGraphs(self.max_graphs, self.capture_after, self.warmup)

    def __getstate__(self) -> Dict:  # nor does a pickled one carry any
        return {"max_graphs": self.max_graphs, "capture_after": self.capture_after, "warmup": self.warmup}

    def __setstate__(self, state: Dict) -> None:
        self.__init__(**state)

    def clear(self) -> None:
        """Drop every graph (and its memory) and every count of signatures seen."""
        self._graphs.clear()
        self._seen.clear()

    def __call__(self, run: Callable[..., Any], tensors: Sequence[Optional[Tensor]], constants: Tuple):
        """``run(*tensors)``, eagerly or from the signature's graph."""
        key = _signature(tensors, constants)
        graph = self._graphs.get(key)
        if graph is not None:
            self._graphs.move_to_end(key)
            self.counts["replays"] += 1
            return graph(tensors)
        seen = self._seen.get(key, 0) + 1
        if seen < self.capture_after:
            out = run(*tensors)  # a call the checks refuse is not counted
            self._seen.pop(key, None)
            self._seen[key] = seen
            while len(self._seen) > 4 * self.max_graphs:  # signatures seen once long ago are forgotten
                self._seen.popitem(last=False)
            self.counts["eager"] += 1
            return out
        self._seen.pop(key, None)
        graph = GraphedCall(run, tensors, self.warmup)
        self._graphs[key] = graph
        self.counts["captures"] += 1
        while len(self._graphs) > self.max_graphs:
            self._graphs.popitem(last=False)
            self.counts["evictions"] += 1
        return graph.result()


__all__ = ["InferenceGraphs", "GraphedCall", "why_not_graphed", "capturable_device", "capture_context", "CudaGraphRunner"]
