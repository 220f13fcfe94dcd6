"""CUDA graphs of a module's calls, captured and replayed by the module itself.

    attn = KnarpeAttention(256, 4, cuda_graphs=True).cuda()
    with torch.no_grad():
        out = attn(q, kv, q_pose, kv_pose, 36)   # 1st call of this signature: eager
        out = attn(q, kv, q_pose, kv_pose, 36)   # 2nd: captured, then replayed from now on
    for batch in loader:                         # training calls: a forward and a backward graph
        out = attn(q, kv, q_pose, kv_pose, 36)
        loss_fn(out).backward()                  # replays the backward graph

Why: an eager KNARPE call is bound by the host, not the GPU. On session 41's H100 an intra-map
inference call (B = 1) enqueued 0.73 ms of host work (Python, ~8 launches, the checks) for
0.12 ms of kernels, and a training call of a layer ~2.9 ms of host work for ~0.9 ms of kernels
at B = 3; replayed from a CUDA graph the same call costs one launch (two with its backward).
Training and streaming call the same layer with the same padded shapes every step, which is
what a graph needs.

What a call does with ``cuda_graphs=True``:

* It is *graphable* when it runs on CUDA tensors, outside any CUDA-graph capture (and
  ``graph_mode``, which ``hptr.graphs`` and other captures run their warm-ups in), any
  torch.compile trace, any torch.func transform and any backward pass (activation checkpointing's
  recomputation); a call that autograd records also needs no saved-tensor hooks in effect
  (checkpointing's forward, ``save_on_cpu``: what it saves must go through them). Any other call
  runs eagerly, as without the option (:func:`why_not_graphed` says why).
* Its *signature* is everything a graph freezes: every tensor argument's shape, strides, dtype,
  device and ``requires_grad``, which arguments are the same tensor (``q is kv``: self-attention
  projects once), the non-tensor arguments (``k``, a float ``dist_limit``, ``return_knn``), the
  module's training mode and dropout, the autocast state, the TF32 and deterministic-algorithms
  settings, grad mode, and each parameter's storage, dtype and ``requires_grad``.
* The first ``capture_after - 1`` calls of a signature run eagerly (one-off shapes are never
  captured); the next one warms up on a side stream and captures, and every later call copies its
  tensors into the graph's static inputs, replays, and returns **copies** of the outputs (the
  caller may keep them; the next call does not overwrite them).
* Inference calls (no autograd) replay one graph. Calls that autograd records (training) replay a
  forward graph inside one autograd node, whose backward replays a backward graph captured with
  it (as ``torch.cuda.make_graphed_callables`` does); the gradients of the inputs and parameters
  are handed to autograd as copies (views of one copy per kind and dtype: :class:`_GradPacking`)
  and accumulate into ``.grad`` as usual. Until a replay's
  backward has run, the saved tensors in the graphs' memory are that replay's: a second call with
  the same signature before it (a module called twice in one forward) runs eagerly (``busy``).
  No double backward (as the eager fused op).
* Dropout draws new masks on every replay (a seed drawn on the device inside the graph; the
  backward reads the same one).
* At most ``max_graphs`` signatures keep graphs (the least recently used one goes first, and its
  memory with it); :meth:`ModuleGraphs.clear` drops all of them. A training signature's memory is
  that of one eager training call (its saved tensors and the backward's buffers).

What a replay still sees: in-place updates of the parameters (``load_state_dict``, an optimizer
step, ``copy_``): the graph reads their storage, and the weight-derived tensors an inference graph
pins are recomputed first (``knarpe_kernels.derived``). A parameter replaced or moved (``.to()``)
changes the signature: the next calls capture anew. Environment settings read at capture
(``KNARPE_*`` variables) are frozen into the graph. Not for concurrent calls from several threads
or streams on one module: one graph has one set of static inputs. Captures run in
``capture_error_mode="thread_local"`` (:data:`CAPTURE_ERROR_MODE`): other threads may use CUDA
meanwhile (a DataLoader's pin-memory thread); one capture at a time in the process: a call that
finds another thread capturing runs eagerly and captures at a later call.
"""

from __future__ import annotations

import collections
import contextlib
import threading
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import torch
import torch.utils._pytree as pytree
from torch import Tensor
from torch.autograd.function import once_differentiable

from .derived import DerivedPins, pinned_for_capture
from .dispatch import gc_paused, graph_mode, graph_mode_on


@contextlib.contextmanager
def capture_context(autocast_dtype: Optional[torch.dtype], pins: Optional[DerivedPins] = None,
                    grad: bool = False) -> Iterator[None]:
    """What warm-up runs and their capture run in: no_grad (``grad``: autograd on, outside
    inference mode), the kernels' graph launch plans (``graph_mode``: warm-up and capture launch
    the same kernels), the caller's autocast policy with the weight-cast cache off (cached casts
    would live outside the graph's pool and be freed when the caller's autocast context exits),
    and the weight-derived tensors pinned (``pins``; nothing is derived and kept for weights that
    autograd tracks)."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(graph_mode())
        if grad:
            stack.enter_context(torch.inference_mode(False))
            stack.enter_context(torch.enable_grad())
        else:
            stack.enter_context(torch.no_grad())
        if autocast_dtype is not None:
            stack.enter_context(torch.autocast("cuda", dtype=autocast_dtype, cache_enabled=False))
        if pins is not None:
            stack.enter_context(pinned_for_capture(pins))
        yield


# The module captures lazily, in the middle of a user's loop, where other threads use CUDA too: a
# DataLoader's pin-memory thread calls cudaHostAlloc for every new pinned batch. Under the default
# "global" mode any thread's unsafe call during a capture invalidates it (and the error surfaces in
# that thread, which then fails the next batch fetch); "thread_local" restricts only the capturing
# thread. Other threads' work is not captured either way (capture follows the stream), and the
# allocator sends only the capture stream's allocations to the graph's pool.
CAPTURE_ERROR_MODE = "thread_local"
# One capture at a time in the process, whatever module takes it: nn.DataParallel runs replicas
# (which share their module's ModuleGraphs) in one thread per GPU, and a call that finds another
# thread capturing runs eagerly and tries again at its next call.
_CAPTURE_LOCK = threading.Lock()


class CudaGraphRunner:
    """Side-stream warm-up, capture, replay (``torch.cuda.CUDAGraph``); CPU tests replace it."""

    def __init__(self, device: torch.device, warmup: int, pool=None) -> None:
        self.device, self.warmup, self.pool_handle = device, warmup, pool
        self.graph: Optional[torch.cuda.CUDAGraph] = None

    def capture(self, run: Callable[[], Any], context: Callable[[], Any],
                warmup_run: Optional[Callable[[], Any]] = None) -> Any:
        """``warmup`` runs of ``warmup_run`` (default ``run``) on a side stream, then ``run``
        captured; returns what the captured run returned (its static outputs)."""
        with torch.cuda.device(self.device):
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side), context():
                for _ in range(self.warmup):
                    (warmup_run or run)()
            torch.cuda.current_stream().wait_stream(side)
            torch.cuda.synchronize()
            graph = torch.cuda.CUDAGraph()
            with gc_paused(), torch.cuda.graph(graph, pool=self.pool_handle, capture_error_mode=CAPTURE_ERROR_MODE), \
                    context():
                out = run()
            self.graph = graph
            return out

    def replay(self) -> None:
        self.graph.replay()

    def pool(self):
        return self.graph.pool()


def new_runner(device: torch.device, warmup: int, pool=None) -> CudaGraphRunner:
    return CudaGraphRunner(device, warmup, pool)


def capturable_device(device: torch.device) -> Optional[str]:
    """None when work on ``device`` can be captured now, else why not (CPU tests replace it)."""
    if device.type != "cuda":
        return f"the inputs are on {device}: CUDA graphs capture CUDA work only"
    if torch.cuda.is_current_stream_capturing():
        return "a CUDA graph capture is in progress: the call becomes part of it"
    return None


def why_not_graphed(device: torch.device) -> Optional[str]:
    """None when a call on ``device`` may go through a module's graphs now, else why it runs eagerly."""
    why = capturable_device(device)
    if why is not None:
        return why
    if torch.compiler.is_compiling():
        return "torch.compile is tracing the call: the compiled graph decides"
    if graph_mode_on():
        return "inside knarpe_kernels.graph_mode: the caller warms up or captures a graph of its own"
    if _inside_functorch_transform():
        return "inside a torch.func transform (grad, vmap, jvp): its wrapped tensors cannot be a graph's inputs"
    if _inside_backward():
        return ("called inside a backward pass (activation checkpointing recomputes the forward there, and may stop "
                "it part-way): the call runs eagerly")
    return None


def _saved_tensor_hooks_active() -> bool:
    """Whether ``torch.autograd.graph.saved_tensors_hooks`` are in effect (torch.utils.checkpoint's
    non-reentrant forward, ``save_on_cpu``)."""
    top = getattr(torch._C._autograd, "_top_saved_tensors_default_hooks", None)
    return top is not None and top(False) is not None


def _inside_functorch_transform() -> bool:
    peek = getattr(getattr(torch._C, "_functorch", None), "peek_interpreter_stack", None)
    return peek is not None and peek() is not None


def _inside_backward() -> bool:
    """Whether the autograd engine is running a backward on this thread (torch.utils.checkpoint's
    own test for it)."""
    task_id = getattr(torch._C, "_current_graph_task_id", None)
    return task_id is not None and task_id() != -1


def needs_autograd(tensors: Sequence[Optional[Tensor]], params: Sequence[Optional[Tensor]]) -> bool:
    """Whether autograd records a call with these inputs and parameters."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (*tensors, *params))


def _signature(tensors: Sequence[Optional[Tensor]], constants: Tuple) -> Tuple:
    # one pass (every call computes it: its host time is part of a replay's); each tensor's entry
    # ends with the slot of its first occurrence (aliases: ``q is kv``)
    firsts: Dict[int, int] = {}
    layout = tuple(None if t is None else
                   (t.shape, t.stride(), t.dtype, t.device, t.requires_grad, firsts.setdefault(id(t), i))
                   for i, t in enumerate(tensors))
    return (layout, constants, _autocast_dtype(), torch.backends.cuda.matmul.allow_tf32, torch.is_grad_enabled(),
            torch.are_deterministic_algorithms_enabled())


def _autocast_dtype() -> Optional[torch.dtype]:
    return torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None


def _static_inputs(tensors: Sequence[Optional[Tensor]], keep_requires_grad: bool) -> Tuple[List[Optional[Tensor]], List[int]]:
    """A static buffer per distinct input tensor (aliases kept: ``q is kv`` stays so; with
    ``keep_requires_grad`` a buffer requires grad where its input does) and the slots of each
    tensor's first occurrence, the ones a call copies in."""
    statics: List[Optional[Tensor]] = []
    copy_slots: List[int] = []
    firsts: Dict[int, int] = {}
    with torch.inference_mode(False), torch.no_grad():  # normal tensors: copied into anywhere
        for i, t in enumerate(tensors):
            if t is None:
                statics.append(None)
            elif id(t) in firsts:
                statics.append(statics[firsts[id(t)]])
            else:
                firsts[id(t)] = i
                copy_slots.append(i)
                buf = torch.empty_like(t, memory_format=torch.preserve_format)
                buf.copy_(t)
                statics.append(buf.requires_grad_(keep_requires_grad and t.requires_grad))
    return statics, copy_slots


def cut_into_views(flat: Tensor, templates: Sequence[Tensor]) -> List[Tensor]:
    """``flat`` cut into views shaped as ``templates`` (consecutive, in order; meta tensors do):
    one C++ call where torch has it (the one DDP's bucketing uses)."""
    cut = getattr(torch._utils, "_unflatten_dense_tensors", None)
    if cut is not None:
        return list(cut(flat, templates))
    views, offset = [], 0
    for t in templates:
        views.append(flat[offset:offset + t.numel()].view(t.shape))
        offset += t.numel()
    return views


def _copy_groups(statics: Sequence[Optional[Tensor]], copy_slots: Sequence[int]) -> List[Tuple[List[Tensor], List[int]]]:
    """The copy slots grouped by dtype, each group with its static buffers: a call copies a group
    in with one ``torch._foreach_copy_`` (one multi-tensor kernel on CUDA where a copy_ per tensor
    is a cudaMemcpyAsync each; session 46's H100 host took ~25 us per copy)."""
    groups: Dict[torch.dtype, List[int]] = {}
    for i in copy_slots:
        groups.setdefault(statics[i].dtype, []).append(i)
    return [([statics[i] for i in slots], slots) for slots in groups.values()]


def _copy_in(groups: Sequence[Tuple[List[Tensor], List[int]]], tensors: Sequence[Optional[Tensor]]) -> None:
    with torch.no_grad():
        for buffers, slots in groups:
            if len(slots) == 1:
                buffers[0].copy_(tensors[slots[0]])
            else:
                torch._foreach_copy_(buffers, [tensors[i] for i in slots])


class _GradPacking:
    """How the backward graph hands its gradients over cheaply: inside the capture the contiguous
    gradients of one kind (inputs, parameters) and dtype are concatenated into one flat static
    buffer (:meth:`pack`), so a replay clones one buffer per group and hands autograd views of it
    (:meth:`unpack`) instead of cloning each tensor (an allocation and a copy each, ~9 per layer).
    Inputs and parameters are packed apart: a parameter's ``.grad`` may keep its group's storage
    alive, and should not keep the larger input gradients with it. A gradient alone in its group
    or not contiguous travels as itself."""

    def __init__(self, grads: Sequence[Tensor], is_param: Sequence[bool]) -> None:
        groups: Dict[Tuple[bool, torch.dtype], List[int]] = {}
        for j, (g, param) in enumerate(zip(grads, is_param)):
            key = (param, g.dtype) if g.is_contiguous() else ("alone", j)
            groups.setdefault(key, []).append(j)
        self.groups = list(groups.values())  # the packed tensors, in order: their members
        self.count = len(grads)
        # shape templates of each group's members (meta tensors: no memory) for one C++ call that
        # cuts a flat clone into views (the one DDP's bucketing uses; Python slicing costs ~5 us a
        # view on the host)
        self.templates = [[torch.empty(grads[j].shape, device="meta") for j in m] for m in self.groups]

    def pack(self, grads: Sequence[Tensor]) -> List[Tensor]:
        return [grads[m[0]] if len(m) == 1 else torch.cat([grads[j].reshape(-1) for j in m]) for m in self.groups]

    def unpack(self, packed: Sequence[Tensor]) -> List[Tensor]:
        out: List[Optional[Tensor]] = [None] * self.count
        for members, templates, t in zip(self.groups, self.templates, packed):
            if len(members) == 1:
                out[members[0]] = t
                continue
            for j, view in zip(members, cut_into_views(t, templates)):
                out[j] = view
        return out


def _capture_failed(what: str, exc: Exception) -> RuntimeError:
    return RuntimeError(
        f"capturing this {what} call in a CUDA graph failed ({type(exc).__name__}: {exc}); its eager calls ran. "
        f"Construct the module with cuda_graphs=False to keep every call eager, and please report the shapes. "
        f"A failed capture can leave this process's CUDA state unusable (torch keeps its random number generator "
        f"in capture mode): restart the process rather than continue")


class GraphedCall:
    """One signature's graph of an inference call: static inputs, the captured outputs, the
    pinned weight-derived tensors."""

    def __init__(self, run: Callable[..., Any], tensors: Sequence[Optional[Tensor]], warmup: int) -> None:
        self.autocast_dtype = _autocast_dtype()
        device = next(t.device for t in tensors if t is not None)
        self.static_inputs, copy_slots = _static_inputs(tensors, keep_requires_grad=False)
        statics = self.static_inputs
        self.copy_groups = _copy_groups(statics, copy_slots)
        self.pins = DerivedPins()
        self.runner = new_runner(device, warmup)
        try:
            out = self.runner.capture(lambda: run(*statics), lambda: capture_context(self.autocast_dtype, self.pins))
        except Exception as exc:  # noqa: BLE001 - re-raised with what to do
            raise _capture_failed("inference", exc) from exc
        self._out_leaves, self._out_spec = pytree.tree_flatten(out)
        self.runner.replay()  # the static outputs hold this call's result

    def busy(self) -> bool:
        return False

    def result(self):
        return pytree.tree_unflatten([t.clone() if isinstance(t, Tensor) else t for t in self._out_leaves],
                                     self._out_spec)

    def __call__(self, tensors: Sequence[Optional[Tensor]]):
        _copy_in(self.copy_groups, tensors)
        self.pins.refresh()
        self.runner.replay()
        return self.result()


class TrainingGraphedCall:
    """One signature's graphs of a call that autograd records, as
    ``torch.cuda.make_graphed_callables`` makes them for a callable: a forward graph, which
    leaves what the backward reads (the kernels' saved tensors) in the graphs' pool, and a
    backward graph over static output gradients, in the same pool. A call copies its inputs in
    and replays the forward inside an autograd node (``_ReplayedCall``); that node's backward
    copies the output gradients in, replays the backward and hands autograd copies of the static
    gradients of the inputs and parameters (autograd accumulates them into ``.grad`` as usual).

    One replay at a time: until a replay's backward has run (or its outputs and graph are
    freed without one), the saved tensors belong to it, so ``busy()`` and the next call with
    this signature runs eagerly. A backward after a later replay overwrote them (a second
    backward through a retained graph) raises instead of returning gradients of other inputs.
    """

    def __init__(self, run: Callable[..., Any], tensors: Sequence[Optional[Tensor]],
                 params: Sequence[Optional[Tensor]], warmup: int) -> None:
        self.autocast_dtype = _autocast_dtype()
        device = next(t.device for t in tensors if t is not None)
        self.static_inputs, copy_slots = _static_inputs(tensors, keep_requires_grad=True)
        statics = self.static_inputs
        self.copy_groups = _copy_groups(statics, copy_slots)
        self.grad_slots = [i for i in copy_slots if statics[i].requires_grad]
        # The captured run differentiates aliases of the trainable parameters (same storage, so
        # in-place updates are read; leaves of their own): a parameter's AccumulateGrad node
        # kept alive by the caller's earlier graph (a loss held for logging) carries the stream it
        # was made on, and the backward capture would sync with it ("legacy stream depends on a
        # capturing stream"). The aliases' nodes are made in the capture, on its stream.
        trainable = {i: p.detach().requires_grad_(True) for i, p in enumerate(params)
                     if p is not None and p.requires_grad}
        weights = tuple(trainable.get(i, p) for i, p in enumerate(params))
        self.params = [params[i] for i in trainable]
        targets = [statics[i] for i in self.grad_slots] + list(trainable.values())
        self.generation, self.pending = 0, None
        state: Dict[str, Any] = {}

        def forward():
            state.pop("outputs", None)  # the last warm-up's graph goes first (its nodes' streams)
            out = run(*statics, weights=weights) if params else run(*statics)
            state["outputs"] = [t for t in pytree.tree_leaves(out) if isinstance(t, Tensor) and t.requires_grad]
            return out

        def warmup_step():  # a forward and its backward: lazy initialisation, autotuning of both
            forward()
            outs = state["outputs"]
            with torch.autocast("cuda", enabled=False):  # as a caller's backward runs: outside autocast
                torch.autograd.grad(outs, targets, [torch.ones_like(o) for o in outs], allow_unused=True)

        def backward():
            # retain_graph: the saved tensors stay allocated through the capture, so nothing the
            # backward graph allocates (its temporaries, the packed gradients) can take their memory
            # in the shared pool; a retained graph's second backward reads them intact
            with torch.autocast("cuda", enabled=False):
                grads = torch.autograd.grad(state["outputs"], targets, self.static_grad_outputs, allow_unused=True,
                                            retain_graph=True)
            state["present"] = [g is not None for g in grads]
            present = [g for g in grads if g is not None]
            if "packing" not in state:
                is_param = [j >= len(self.grad_slots) for j, g in enumerate(grads) if g is not None]
                state["packing"] = _GradPacking(present, is_param)
            return state["packing"].pack(present)

        def context():
            return capture_context(self.autocast_dtype, grad=True)

        self.forward_runner = new_runner(device, warmup)
        try:
            out = self.forward_runner.capture(forward, context, warmup_run=warmup_step)
            self._out_leaves, self._out_spec = pytree.tree_flatten(out)
            self.differentiable = [isinstance(t, Tensor) and t.requires_grad for t in self._out_leaves]
            if not any(self.differentiable):
                raise RuntimeError("no output of the captured call requires grad")
            with torch.no_grad():
                self.static_grad_outputs = [torch.empty_like(o) for o in state["outputs"]]
            self.backward_runner = new_runner(device, 0, pool=self.forward_runner.pool())
            self.static_packed_grads = self.backward_runner.capture(backward, context)
        except Exception as exc:  # noqa: BLE001 - re-raised with what to do
            raise _capture_failed("training", exc) from exc
        self.grad_present, self.grad_packing = state["present"], state["packing"]

    def busy(self) -> bool:
        return self.pending is not None

    def begin(self) -> int:
        self.generation += 1
        self.pending = self.generation
        return self.generation

    def end(self, generation: int) -> None:
        if self.pending == generation:
            self.pending = None

    def __call__(self, tensors: Sequence[Optional[Tensor]]):
        _copy_in(self.copy_groups, tensors)
        inputs = [tensors[i] for i in self.grad_slots] + self.params
        leaves = _ReplayedCall.apply(self, *inputs)
        return pytree.tree_unflatten(list(leaves), self._out_spec)


class _Release:
    """Held by a replay's autograd node: frees the graphs for the next replay when the node goes
    without a backward (its outputs dropped)."""

    __slots__ = ("call", "generation")

    def __init__(self, call: TrainingGraphedCall, generation: int) -> None:
        self.call, self.generation = call, generation

    def __del__(self) -> None:
        self.call.end(self.generation)


class _ReplayedCall(torch.autograd.Function):
    """forward(call, *inputs needing grad, *parameters needing grad) -> the call's output leaves
    (copies), from the forward graph; backward from the backward graph. No double backward."""

    @staticmethod
    def forward(ctx, call: TrainingGraphedCall, *inputs):
        ctx.call = call
        ctx.generation = call.begin()
        ctx.release = _Release(call, ctx.generation)
        call.forward_runner.replay()
        outs = tuple(t.clone() if isinstance(t, Tensor) else t for t in call._out_leaves)
        ctx.mark_non_differentiable(*[o for o, d in zip(outs, call.differentiable) if not d and isinstance(o, Tensor)])
        return outs

    @staticmethod
    @once_differentiable
    def backward(ctx, *grads):
        call: TrainingGraphedCall = ctx.call
        if call.generation != ctx.generation:
            raise RuntimeError(
                "this KnarpeAttention call was replayed from the module's CUDA graph, and the module was called "
                "again (another replay of the same graph) before this second backward through it: the saved "
                "tensors it needs were overwritten. Backward through a graphed call once (no retain_graph reuse "
                "across calls), or construct the module with cuda_graphs=False")
        for buf, g in zip(call.static_grad_outputs, (g for g, d in zip(grads, call.differentiable) if d)):
            if g is None:
                buf.zero_()
            else:
                buf.copy_(g)
        call.backward_runner.replay()
        call.end(ctx.generation)
        # copies: autograd and its hooks may keep what they are handed; the next replay rewrites these
        copies = iter(call.grad_packing.unpack([t.clone() for t in call.static_packed_grads]))
        return (None, *[next(copies) if present else None for present in call.grad_present])


class ModuleGraphs:
    """A module's graphs, by signature (see the module docstring). ``counts`` says what the calls
    did: ``eager`` (signature not seen often enough yet), ``captures``, ``replays``, ``busy``
    (eager: the signature's training graphs still wait for an earlier replay's backward),
    ``evictions``. ``training=False`` keeps calls that autograd records eager."""

    def __init__(self, max_graphs: int = 4, capture_after: int = 2, warmup: int = 2, training: bool = True) -> None:
        for name, value, low in (("max_graphs", max_graphs, 1), ("capture_after", capture_after, 1),
                                 ("warmup", warmup, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        if not isinstance(training, bool):
            raise TypeError(f"training must be a bool, got {type(training).__name__}")
        self.max_graphs, self.capture_after, self.warmup = max_graphs, capture_after, warmup
        self.training = training
        self._graphs: "collections.OrderedDict[Tuple, Any]" = collections.OrderedDict()
        self._seen: "collections.OrderedDict[Tuple, int]" = collections.OrderedDict()
        self.counts = {"eager": 0, "captures": 0, "replays": 0, "busy": 0, "evictions": 0}

    def __len__(self) -> int:
        return len(self._graphs)

    def _settings(self) -> Dict:
        return {"max_graphs": self.max_graphs, "capture_after": self.capture_after, "warmup": self.warmup,
                "training": self.training}

    def __deepcopy__(self, memo) -> "ModuleGraphs":  # a copied module starts with no graphs
        return ModuleGraphs(**self._settings())

    def __getstate__(self) -> Dict:  # nor does a pickled one carry any
        return self._settings()

    def __setstate__(self, state: Dict) -> None:
        self.__init__(**state)

    def clear(self) -> None:
        """Drop every graph (and its memory) and every count of signatures seen. (A training
        replay still waiting for its backward keeps its graphs until then.)"""
        self._graphs.clear()
        self._seen.clear()

    def why_not(self, autograd: bool) -> Optional[str]:
        """None when the graphs take a call (``autograd``: one autograd records), else why not."""
        if autograd and not self.training:
            return "autograd records the call and the module's graphs are for inference calls (training=False)"
        if autograd and _saved_tensor_hooks_active():
            return ("saved-tensor hooks are active (activation checkpointing, torch.autograd.graph.save_on_cpu): what "
                    "a call saves for its backward must go through them, and a replay keeps it in the graphs' memory")
        return None

    def __call__(self, run: Callable[..., Any], tensors: Sequence[Optional[Tensor]], constants: Tuple,
                 params: Sequence[Optional[Tensor]] = ()):
        """``run(*tensors)``, eagerly or from the signature's graphs (``params``: the module's
        parameters, which a call that autograd records differentiates)."""
        key = _signature(tensors, constants)
        graph = self._graphs.get(key)
        if graph is not None:
            self._graphs.move_to_end(key)
            if graph.busy():
                self.counts["busy"] += 1
                return run(*tensors)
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
        if not _CAPTURE_LOCK.acquire(blocking=False):  # another thread captures: eager, and later again
            self.counts["eager"] += 1
            return run(*tensors)
        try:
            self._seen.pop(key, None)
            if needs_autograd(tensors, params):
                graph = TrainingGraphedCall(run, tensors, params, self.warmup)
            else:
                graph = GraphedCall(run, tensors, self.warmup)
        finally:
            _CAPTURE_LOCK.release()
        self._graphs[key] = graph
        self.counts["captures"] += 1
        while len(self._graphs) > self.max_graphs:
            self._graphs.popitem(last=False)
            self.counts["evictions"] += 1
        return graph(tensors) if isinstance(graph, TrainingGraphedCall) else graph.result()


__all__ = ["ModuleGraphs", "GraphedCall", "TrainingGraphedCall", "why_not_graphed", "needs_autograd",
           "capturable_device", "capture_context", "CudaGraphRunner"]
