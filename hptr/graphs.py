"""CUDA graphs for fixed-size calls: the HPTR streaming step, and any KnarpeAttention call.

    session = model.stream(map_valid, map_attr, map_pose)
    step = hptr.graphs.capture_step(session, example_step_inputs)   # dict or tuple, step order
    valid, conf, pred = step(**new_step_inputs)     # copy in, replay, return the static outputs

    train = hptr.graphs.capture_train_step(model.train(), opt, loss_fn, **batch)  # opt capturable
    loss = train(**next_batch)                      # forward, loss, backward, optimizer step

    g = hptr.graphs.capture(attn, q, kv, q_pose, kv_pose, 36)      # a KnarpeAttention call
    out = g(q2, kv2, q_pose2, kv_pose2, 36)

How it works (the PyTorch recipe, ``torch.cuda.graphs``): the example inputs are copied into
static buffers; ``fn`` runs ``warmup`` times on a side stream (lazy initialisation, cuBLAS
handles, Triton compilation and autotuning all happen there), then once under
``torch.cuda.graph`` capture; the graph is replayed once so that the static outputs hold the
example's result. Each call validates the new inputs against the captured ones (same shapes,
dtypes and devices, else ``ValueError`` naming the argument; non-tensor arguments must equal
the captured values), copies them into the static buffers and replays.

**The outputs are the graph's static tensors: the next call overwrites them.** Keep a result
past the next call with ``clone=True`` (per call, or as the capture-time default) or
``.clone()`` it yourself.

What is frozen at capture time, and what is not:

* shapes, dtypes, devices, non-tensor arguments, the model's configuration and the Python
  control flow (fixed-size steps: pad agents and lights to a fixed count, mark padding invalid);
* the precision policy: under ``torch.autocast`` at capture, the graph computes in the autocast
  dtype on every replay, whatever the context of the call. Capture runs autocast with its
  weight-cast cache disabled: cached casts would live outside the graph's memory and be freed
  when the caller's autocast context exits, and the graph would read freed memory. hptr's
  Linear and LayerNorm layers keep their own casts (``hptr.layers``) as weight-derived tensors, pinned
  like the KNARPE layers' below; any other autocast cast is part of the graph. Either way
  in-place weight updates are seen;
* parameters and buffers are read from their storage on every replay: in-place updates
  (``load_state_dict``, ``optimizer.step()``, ``copy_``) are seen; replacing a parameter object
  or moving the model (``.to()``) is not: capture again. The KNARPE layers' weight-derived
  tensors (casts, the folded 1/sqrt(d_head), the internal channel order) and the Linear and
  LayerNorm layers' autocast casts are not recomputed in the graph (a WOMD streaming step
  captured without them launches 120 kernels more in fp32, 447 in bf16, counted on the CPU):
  the graph reads the ones the warm-up made, and each call first recomputes those whose weight
  changed in place (``knarpe_kernels.derived``), and raises RuntimeError when a weight they come
  from was replaced or moved;
* the map of a streaming session: :func:`capture_step` works on a private copy of the session's
  :class:`hptr.model.MapEncoding` (the user's session is never aliased);
  :meth:`GraphedStep.set_map` copies another encoding of the same shapes into it.

:func:`capture` and :func:`capture_step` are for inference: capture and replay run under
``torch.no_grad``, and a module in training mode with dropout gets a warning (capture in
``eval()`` mode). :func:`capture_train_step` captures a whole training step instead (forward,
loss, backward, optimizer step; dropout masks are drawn anew on every replay). Not thread-safe:
one graph, one set of static buffers.

CPU tensors cannot be captured: :func:`capture` and :func:`capture_step` raise ``ValueError``
naming the first CPU tensor (and saying whether CUDA is available at all).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.utils._pytree as pytree
from torch import Tensor

from knarpe_kernels.derived import DerivedPins
from knarpe_kernels.graphed import CudaGraphRunner, capture_context

from .model import MapEncoding
from .stream import StreamSession

STEP_ARGS = ("agent_valid", "agent_type", "agent_attr", "agent_pose", "tl_valid", "tl_attr", "tl_pose")

__all__ = ["capture", "capture_step", "capture_train_step", "GraphedCallable", "GraphedStep", "GraphedTrainStep",
           "STEP_ARGS"]


# ----------------------------------------------------------------------------------------------
# input specs: what was captured, and the check of every new call against it
@dataclasses.dataclass(frozen=True)
class _TensorSpec:
    shape: Tuple[int, ...]
    dtype: torch.dtype
    device: torch.device

    @staticmethod
    def of(t: Tensor) -> "_TensorSpec":
        return _TensorSpec(tuple(t.shape), t.dtype, t.device)

    def check(self, name: str, t: Any) -> None:
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a tensor of shape {list(self.shape)}, dtype {self.dtype} on "
                             f"{self.device} (as captured), got {type(t).__name__}")
        if tuple(t.shape) != self.shape:
            raise ValueError(f"{name} has shape {list(t.shape)} but the graph was captured with "
                             f"{list(self.shape)}: capture another graph for another size (or pad)")
        if t.dtype != self.dtype:
            raise ValueError(f"{name} has dtype {t.dtype} but the graph was captured with {self.dtype}")
        if t.device != self.device:
            raise ValueError(f"{name} is on {t.device} but the graph was captured on {self.device}")


def _leaf_name(base: str, path) -> str:
    return base + pytree.keystr(path) if path else base


class _InputSpec:
    """The flattened arguments of a captured call: static buffers for tensors, constants otherwise.

    ``args`` are named ``args[i]`` (or by ``arg_names``), ``kwargs`` by their key; nested
    containers (e.g. ``knn=(idx, masked)``) add their path: ``knn[0]``.
    """

    def __init__(self, args: Sequence[Any], kwargs: Mapping[str, Any], arg_names: Optional[Sequence[str]] = None):
        self.n_args = len(args)
        self.arg_names = list(arg_names) if arg_names is not None else [f"args[{i}]" for i in range(len(args))]
        self.kw_names = sorted(kwargs)
        self.names: List[str] = []
        self.specs: List[Optional[_TensorSpec]] = []  # None: a constant leaf
        self.constants: List[Any] = []
        self.treespecs = []
        for base, value in self._top_level(args, kwargs):
            leaves, spec = pytree.tree_flatten_with_path(value)
            self.treespecs.append(spec)
            for path, leaf in leaves:
                self.names.append(_leaf_name(base, path))
                self.specs.append(_TensorSpec.of(leaf) if isinstance(leaf, Tensor) else None)
                self.constants.append(None if isinstance(leaf, Tensor) else leaf)

    def _top_level(self, args, kwargs):
        return [*zip(self.arg_names, args), *((k, kwargs[k]) for k in self.kw_names)]

    def tensor_leaves(self, args, kwargs) -> List[Tuple[str, Tensor]]:
        out = []
        for name, spec, leaf in zip(self.names, self.specs, self.flatten(args, kwargs, check=False)):
            if spec is not None:
                out.append((name, leaf))
        return out

    def flatten(self, args: Sequence[Any], kwargs: Mapping[str, Any], check: bool = True) -> List[Any]:
        """The leaves of a new call, validated against the captured call when ``check``."""
        if check:
            if len(args) != self.n_args:
                raise TypeError(f"the graph was captured with {self.n_args} positional argument(s), got {len(args)}")
            if sorted(kwargs) != self.kw_names:
                missing = sorted(set(self.kw_names) - set(kwargs))
                extra = sorted(set(kwargs) - set(self.kw_names))
                raise TypeError(f"keyword arguments differ from the captured call: missing {missing}, "
                                f"unexpected {extra}")
        leaves: List[Any] = []
        for (base, value), treespec in zip(self._top_level(args, kwargs), self.treespecs):
            flat, spec = pytree.tree_flatten(value)
            if check and spec != treespec:
                raise ValueError(f"{base} has structure {spec} but the graph was captured with {treespec}")
            leaves.extend(flat)
        if check:
            for name, spec, const, leaf in zip(self.names, self.specs, self.constants, leaves):
                if spec is not None:
                    spec.check(name, leaf)
                elif isinstance(leaf, Tensor) or not _same_constant(leaf, const):
                    raise ValueError(f"{name} = {_short(leaf)} but the graph was captured with {_short(const)} "
                                     f"(non-tensor arguments are baked into the graph)")
        return leaves

    def unflatten(self, leaves: Sequence[Any]):
        args, kwargs, i = [], {}, 0
        tops = self._top_level([None] * self.n_args, {k: None for k in self.kw_names})
        for (base, _), treespec in zip(tops, self.treespecs):
            n = treespec.num_leaves
            value = pytree.tree_unflatten(list(leaves[i:i + n]), treespec)
            i += n
            if len(args) < self.n_args:
                args.append(value)
            else:
                kwargs[base] = value
        return args, kwargs


def _same_constant(a: Any, b: Any) -> bool:
    if a is b:
        return True
    try:
        return type(a) is type(b) and bool(a == b)
    except Exception:  # noqa: BLE001 - objects without a usable ==
        return False


def _short(x: Any) -> str:
    text = repr(x)
    return text if len(text) <= 60 else text[:57] + "..."


# ----------------------------------------------------------------------------------------------
# device checks and the runner (the part that needs CUDA; tests on CPU replace it)
def _check_capture_device(named_tensors: Sequence[Tuple[str, Tensor]]) -> torch.device:
    """All tensors on one CUDA device; a clear error for CPU tensors. Returns the device."""
    device = None
    first = None
    for name, t in named_tensors:
        if t.device.type != "cuda":
            cuda = ("torch.cuda.is_available() is True: move the model and the inputs there with .cuda()"
                    if torch.cuda.is_available() else "and torch.cuda.is_available() is False here")
            raise ValueError(f"{name} is on {t.device}: CUDA graphs capture CUDA work only ({cuda}). "
                             f"Eager calls work on any device; graphs need CUDA tensors")
        if device is None:
            device, first = t.device, name
        elif t.device != device:
            raise ValueError(f"{name} is on {t.device} but {first} is on {device}: one graph runs on one device")
    if device is None:
        raise ValueError("nothing to capture on a device: the call has no tensor input")
    if torch.cuda.is_available() and torch.cuda.is_current_stream_capturing():
        raise RuntimeError("a CUDA graph capture is already in progress on the current stream")
    return device


def _new_runner(device: torch.device, warmup: int, pool=None):
    # the capture context and the CUDA runner are knarpe_kernels.graphed's (a module's own graphs use them too)
    return CudaGraphRunner(device, warmup, pool)


def _capture_error(what: str, exc: BaseException) -> RuntimeError:
    return RuntimeError(
        f"CUDA graph capture of {what} failed: {type(exc).__name__}: {exc}\nCommon causes: a host "
        f"synchronisation in the captured code (.item(), .cpu(), print of a CUDA tensor, a data-dependent "
        f"shape such as boolean indexing or nonzero), a CPU tensor copied to the GPU inside it, or Triton "
        f"compiling/autotuning during capture (increase warmup)")


def _check_warmup(warmup: Any, before_capture: str) -> None:
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 1:
        raise ValueError(f"warmup must be an int >= 1 ({before_capture} must happen before capture), got {warmup!r}")


def _static_buffers(leaves: Sequence[Any]) -> List[Any]:
    """Copies of the tensor leaves (the graph's static inputs), other leaves as they are: normal
    tensors even under inference_mode, so that later calls may copy into them anywhere."""
    with torch.inference_mode(False), torch.no_grad():
        out: List[Any] = []
        for leaf in leaves:
            if isinstance(leaf, Tensor):
                buf = torch.empty_like(leaf, memory_format=torch.preserve_format)
                buf.copy_(leaf)
                out.append(buf)
            else:
                out.append(leaf)
    return out


def _copy_into(static_inputs: Sequence[Any], leaves: Sequence[Any]) -> None:
    with torch.no_grad():
        for static, new in zip(static_inputs, leaves):
            if isinstance(static, Tensor) and new is not static:
                static.copy_(new)


# ----------------------------------------------------------------------------------------------
# the graphed callables
class GraphedCallable:
    """A captured ``fn(*args, **kwargs)``; see :func:`capture`.

    Attributes:
        static_inputs: the flattened input leaves (static buffers for tensors, constants else),
            in the order of ``input_names``; writing new values into these tensors and calling
            :meth:`replay` skips the copies and the checks.
        static_outputs: ``fn``'s outputs as captured (the graph's tensors, overwritten by every replay).
        derived_pins: the KNARPE weight-derived tensors the graph reads (refreshed before each replay).
        autocast_dtype: the autocast dtype frozen into the graph (None: autocast was off).
    """

    def __init__(self, fn: Callable, args: Sequence[Any], kwargs: Mapping[str, Any], *, warmup: int = 3,
                 clone: bool = False, pool=None, arg_names: Optional[Sequence[str]] = None,
                 what: Optional[str] = None, extra_tensors: Sequence[Tuple[str, Tensor]] = ()) -> None:
        _check_warmup(warmup, "lazy initialisation and Triton autotuning")
        self.fn = fn
        self.clone_default = bool(clone)
        self._what = what or getattr(fn, "__qualname__", None) or type(fn).__name__
        self._spec = _InputSpec(args, kwargs, arg_names)
        tensors = self._spec.tensor_leaves(args, kwargs)
        self.device = _check_capture_device([*tensors, *extra_tensors])
        if isinstance(fn, torch.nn.Module):
            _warn_if_training(fn)
        self.autocast_dtype = (torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None)

        self.static_inputs: List[Any] = _static_buffers(self._spec.flatten(args, kwargs, check=False))
        self._runner = _new_runner(self.device, warmup, pool)
        s_args, s_kwargs = self._spec.unflatten(self.static_inputs)
        self.derived_pins = DerivedPins()

        def run():
            return fn(*s_args, **s_kwargs)

        try:
            out = self._runner.capture(run, lambda: capture_context(self.autocast_dtype, self.derived_pins))
        except Exception as exc:  # noqa: BLE001 - re-raised with the usual causes
            raise _capture_error(self._what, exc) from exc
        self.static_outputs = out
        self._out_leaves, self._out_spec = pytree.tree_flatten(out)
        self._runner.replay()  # the static outputs now hold the example's result
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    # ------------------------------------------------------------------------------------------
    @property
    def input_names(self) -> List[str]:
        return list(self._spec.names)

    def replay(self):
        """Replay on the current static inputs; returns the static outputs (no copies, no input
        checks; derived weights are refreshed as by a call)."""
        self.derived_pins.refresh()
        self._runner.replay()
        return self.static_outputs

    @property
    def pool(self):
        """The graph's memory pool handle (pass it as ``pool=`` to share memory with another capture)."""
        return self._runner.pool()

    def _load(self, leaves: Sequence[Any]) -> None:
        _copy_into(self.static_inputs, leaves)

    def _result(self, clone: Optional[bool]):
        if self.clone_default if clone is None else clone:
            return pytree.tree_unflatten([t.clone() if isinstance(t, Tensor) else t for t in self._out_leaves],
                                         self._out_spec)
        return self.static_outputs

    def __call__(self, *args, clone: Optional[bool] = None, **kwargs):
        """Validate, copy the inputs in, replay; returns the static outputs (``clone=True``: copies).

        The returned tensors are overwritten by the next call unless cloned.
        """
        self._load(self._spec.flatten(args, kwargs))
        self.derived_pins.refresh()
        self._runner.replay()
        return self._result(clone)


def capture(fn: Callable, *example_args, warmup: int = 3, clone: bool = False, pool=None,
            **example_kwargs) -> GraphedCallable:
    """Capture ``fn(*example_args, **example_kwargs)`` into a CUDA graph (inference, no_grad).

    Tensor arguments (also inside tuples/lists/dicts, e.g. ``knn=(idx, masked)``) become static
    buffers; other arguments (``k=36``, ``None``) are constants baked into the graph. For a
    KnarpeAttention call::

        g = capture(attn, q, kv, q_pose, kv_pose, 36, kv_invalid=pad)
        out = g(q2, kv2, q_pose2, kv_pose2, 36, kv_invalid=pad2)   # same shapes; out is static

    The names ``warmup``, ``clone`` and ``pool`` are this function's (``fn`` cannot receive
    keyword arguments of those names through it). ``pool``: a memory pool handle from another
    graph (``GraphedCallable.pool``) to share memory between graphs that never run concurrently.
    """
    what = getattr(fn, "__qualname__", None) or type(fn).__name__
    return GraphedCallable(fn, example_args, example_kwargs, warmup=warmup, clone=clone, pool=pool, what=what)


# ----------------------------------------------------------------------------------------------
# the streaming step
def _map_tensors(enc: MapEncoding) -> List[Tuple[str, Tensor]]:
    out = []
    for f in dataclasses.fields(enc):
        leaves, _ = pytree.tree_flatten_with_path(getattr(enc, f.name))
        out += [(_leaf_name(f"map.{f.name}", path), t) for path, t in leaves if isinstance(t, Tensor)]
    return out


def _clone_map(enc: MapEncoding) -> MapEncoding:
    with torch.inference_mode(False), torch.no_grad():
        return MapEncoding(**{f.name: pytree.tree_map(lambda t: t.detach().clone() if isinstance(t, Tensor) else t,
                                                      getattr(enc, f.name))
                              for f in dataclasses.fields(enc)})


def _has_dropout(module: torch.nn.Module) -> bool:
    for m in module.modules():
        p = m.p if isinstance(m, torch.nn.Dropout) else getattr(m, "dropout", 0.0)
        if isinstance(p, (int, float)) and not isinstance(p, bool) and p > 0:
            return True
    return False


def _warn_if_training(module: torch.nn.Module) -> None:
    if module.training and _has_dropout(module):
        warnings.warn("capturing a module in training mode: dropout masks would be frozen into the graph "
                      "(call .eval() before capturing for inference)", stacklevel=3)


def _step_kwargs(inputs, args: Sequence[Any], kwargs: Mapping[str, Any], where: str) -> Dict[str, Any]:
    """Bind step inputs given as a mapping, a sequence in step order, or positional/keyword arguments."""
    if inputs is not None:
        if args or kwargs:
            raise TypeError(f"{where}: give the step inputs either as one mapping/sequence or as arguments")
        if isinstance(inputs, Mapping):
            kwargs = dict(inputs)
        elif isinstance(inputs, (tuple, list)):
            args = tuple(inputs)
        else:
            raise TypeError(f"{where}: step inputs must be a mapping or a sequence in the order {STEP_ARGS}, "
                            f"got {type(inputs).__name__}")
    if len(args) > len(STEP_ARGS):
        raise TypeError(f"{where}: at most {len(STEP_ARGS)} positional step inputs {STEP_ARGS}, got {len(args)}")
    bound = dict(zip(STEP_ARGS, args))
    for name, value in kwargs.items():
        if name not in STEP_ARGS:
            raise TypeError(f"{where}: unexpected step input {name!r} (the step takes {STEP_ARGS})")
        if name in bound:
            raise TypeError(f"{where}: step input {name!r} given twice")
        bound[name] = value
    missing = [n for n in STEP_ARGS if n not in bound]
    if missing:
        raise TypeError(f"{where}: missing step input(s) {missing}")
    return {n: bound[n] for n in STEP_ARGS}


class GraphedStep(GraphedCallable):
    """A captured :meth:`hptr.stream.StreamSession.step`; see :func:`capture_step`.

    ``step(**inputs)`` (or positionally in step order, or ``step(inputs_dict)``) returns
    ``(valid, conf, pred)`` as ``session.step`` does: the graph's static tensors, overwritten by
    the next call unless ``clone=True``.

    Attributes:
        session: the private session the graph reads (its map is a copy of the captured one).
        static_step_inputs: name -> static input buffer.
    """

    def __init__(self, session: StreamSession, inputs=None, *, warmup: int = 3, clone: bool = False, pool=None,
                 compile: Union[bool, Mapping[str, Any]] = False, **kwargs) -> None:
        if not isinstance(session, StreamSession):
            raise TypeError(f"capture_step needs an hptr StreamSession (model.stream(...)), got "
                            f"{type(session).__name__}")
        compile_options = _compile_options(compile)
        bound = _step_kwargs(inputs, (), kwargs, "capture_step")
        model = session.model
        for name, t in bound.items():
            if not isinstance(t, Tensor):
                raise TypeError(f"capture_step: {name} must be a tensor, got {type(t).__name__}")
        # CPU / mixed devices fail here, before anything is copied
        extra = [*(("the session's model parameters", p) for p in list(model.parameters())[:1]),
                 *_map_tensors(session.map)]
        _check_capture_device([*((n, bound[n]) for n in STEP_ARGS), *extra])
        _warn_if_training(model)
        self.session = StreamSession(model, _clone_map(session.map))
        step = self.session.step
        if compile_options is not None:
            # compiled during the warm-up runs (before the capture), then captured like the eager step
            step = torch.compile(step, **compile_options)
        self.compiled = compile_options is not None
        super().__init__(step, (), bound, warmup=warmup, clone=clone, pool=pool,
                         what="StreamSession.step" + (" (torch.compile)" if self.compiled else ""),
                         extra_tensors=extra)

    @property
    def model(self):
        return self.session.model

    @property
    def static_step_inputs(self) -> Dict[str, Tensor]:
        return dict(zip(self._spec.names, self.static_inputs))

    def __call__(self, *args, clone: Optional[bool] = None, **kwargs):
        inputs = args[0] if len(args) == 1 and isinstance(args[0], Mapping) and not kwargs else None
        bound = _step_kwargs(inputs, () if inputs is not None else args, kwargs, "GraphedStep")
        return super().__call__(clone=clone, **bound)

    def set_map(self, map_encoding: Union[MapEncoding, StreamSession]) -> None:
        """Copy another map's encoding (same shapes: same B, M and k's) into the captured session.

        The next call then predicts on that map, without a new capture.
        """
        enc = map_encoding.map if isinstance(map_encoding, StreamSession) else map_encoding
        if not isinstance(enc, MapEncoding):
            raise TypeError(f"set_map needs a MapEncoding or a StreamSession, got {type(map_encoding).__name__}")
        mine, theirs = _map_tensors(self.session.map), _map_tensors(enc)
        if [n for n, _ in mine] != [n for n, _ in theirs]:
            raise ValueError(f"the map encoding has fields {[n for n, _ in theirs]}, the captured one "
                             f"{[n for n, _ in mine]} (a model with other layer counts?)")
        for (name, dst), (_, src) in zip(mine, theirs):
            _TensorSpec.of(dst).check(name, src)
        with torch.no_grad():
            for (_, dst), (_, src) in zip(mine, theirs):
                dst.copy_(src)


def _compile_options(compile) -> Optional[Dict[str, Any]]:
    """torch.compile keyword arguments for ``capture_step(compile=...)``, None for no compile."""
    if isinstance(compile, bool):
        return dict(COMPILE_DEFAULTS) if compile else None
    if isinstance(compile, Mapping):
        bad = sorted(set(compile) - {"fullgraph", "dynamic", "backend", "mode", "options"})
        if bad:
            raise TypeError(f"compile: unknown torch.compile argument(s) {bad} (allowed: fullgraph, dynamic, "
                            f"backend, mode, options)")
        if compile.get("mode") in ("reduce-overhead", "max-autotune"):
            raise ValueError(f"compile: mode {compile['mode']!r} makes torch.compile capture CUDA graphs itself; "
                             f"capture_step captures the graph: use the default mode or 'max-autotune-no-cudagraphs'")
        if compile.get("backend") == "cudagraphs":
            raise ValueError("compile: backend 'cudagraphs' captures CUDA graphs itself; capture_step captures the "
                             "graph: use inductor (the default) or another backend")
        return {**COMPILE_DEFAULTS, **compile}
    raise TypeError(f"compile must be a bool or a mapping of torch.compile arguments, got {type(compile).__name__}")


# capture_step(compile=True): the step traced whole (no graph breaks), for its fixed shapes
COMPILE_DEFAULTS = {"fullgraph": True, "dynamic": False}


def capture_step(session: StreamSession, example_step_inputs=None, *, warmup: int = 3, clone: bool = False,
                 pool=None, compile: Union[bool, Mapping[str, Any]] = False, **example_kwargs) -> GraphedStep:
    """Capture one fixed-size streaming step of ``session`` into a CUDA graph.

    Args:
        session: ``model.stream(map_valid, map_attr, map_pose)`` on a CUDA model (eval mode).
        example_step_inputs: the seven step inputs, a mapping by name or a sequence in the order
            ``STEP_ARGS`` (or give them as keyword arguments). Their shapes, dtypes and device are
            what every later call must have: pad agents and lights to a fixed count.
        warmup: eager runs on a side stream before the capture (>= 1).
        clone: the default of every call's ``clone`` (return copies instead of the static outputs).
        pool: a memory pool handle (``GraphedCallable.pool``) to share with another graph.
        compile: ``True`` (or a mapping of ``torch.compile`` arguments: fullgraph, dynamic,
            backend, mode, options; defaults ``COMPILE_DEFAULTS``) captures the step compiled by
            ``torch.compile`` instead of the eager one: inductor fuses the small elementwise,
            normalisation and cast launches between the KNARPE kernels (the KNARPE ops stay
            opaque). The compilation happens in the warm-up runs, before the capture (it takes
            tens of seconds). Modes that capture CUDA graphs themselves are refused. The
            compiled step reads the weights on every replay, as the eager one does (the
            weight-derived tensors, casts included, are then computed in the graph, not pinned);
            ``options={"freezing": True}`` folds them into constants instead (faster casts, but
            in-place weight updates are then not seen).

    Run it under ``torch.autocast("cuda", dtype=torch.bfloat16)`` to capture a bf16 step (the
    policy is then frozen into the graph). Returns a :class:`GraphedStep`.
    """
    return GraphedStep(session, example_step_inputs, warmup=warmup, clone=clone, pool=pool, compile=compile,
                       **example_kwargs)


# ----------------------------------------------------------------------------------------------
# the training step
def _check_capturable(optimizer: torch.optim.Optimizer) -> None:
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise TypeError(f"optimizer must be a torch.optim.Optimizer, got {type(optimizer).__name__}")
    for i, group in enumerate(optimizer.param_groups):
        if group.get("capturable") is False:
            raise ValueError(
                f"optimizer.param_groups[{i}] has capturable=False: a CUDA graph cannot capture its step "
                f"(it keeps its step count on the host). Construct it with capturable=True, e.g. "
                f"torch.optim.AdamW(model.parameters(), lr=..., capturable=True)")


class GraphedTrainStep:
    """A captured training step: forward, ``loss_fn``, backward and ``optimizer.step()``; see
    :func:`capture_train_step`.

    Attributes:
        static_inputs: the flattened input leaves (static buffers), in ``input_names`` order.
        static_loss: the loss tensor the graph writes (overwritten by every replay).
        autocast_dtype: the autocast dtype frozen into the graph (None: autocast was off).
    """

    def __init__(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, loss_fn: Callable[[Any], Tensor],
                 args: Sequence[Any], kwargs: Mapping[str, Any], *, warmup: int = 3) -> None:
        _check_warmup(warmup, "lazy initialisation, the optimizer's state and Triton autotuning")
        if not isinstance(model, torch.nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        if not callable(loss_fn):
            raise TypeError(f"loss_fn must be callable (model outputs -> scalar loss), got {type(loss_fn).__name__}")
        _check_capturable(optimizer)
        self.model, self.optimizer, self.loss_fn = model, optimizer, loss_fn
        self._spec = _InputSpec(args, kwargs, None)
        params = [(f"parameter {n}", p) for n, p in model.named_parameters() if p.requires_grad]
        self.device = _check_capture_device([*self._spec.tensor_leaves(args, kwargs), *params])
        self.autocast_dtype = (torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None)
        self.static_inputs: List[Any] = _static_buffers(self._spec.flatten(args, kwargs, check=False))
        s_args, s_kwargs = self._spec.unflatten(self.static_inputs)

        def run():
            loss = loss_fn(model(*s_args, **s_kwargs))
            if not isinstance(loss, Tensor) or loss.numel() != 1 or not loss.requires_grad:
                raise ValueError("loss_fn must return a one-element tensor that requires grad (the loss), got "
                                 + (f"shape {tuple(loss.shape)}, requires_grad={loss.requires_grad}"
                                    if isinstance(loss, Tensor) else type(loss).__name__))
            loss.backward()
            optimizer.step()
            return loss.detach()

        def context():  # graph_mode, autograd on, autocast without its weight-cast cache
            return capture_context(self.autocast_dtype, grad=True)

        def step():
            # grads set to None before the capture are allocated by it (in the graph's pool) and
            # then rewritten, not accumulated, by every replay: the graph holds no zero_grad
            optimizer.zero_grad(set_to_none=True)
            return run()

        self._runner = _new_runner(self.device, warmup)
        try:
            self.static_loss = self._runner.capture(step, context)
        except ValueError:  # loss_fn's result refused by run(), as it is
            raise
        except Exception as exc:  # noqa: BLE001 - re-raised with the usual causes
            raise _capture_error("the training step", exc) from exc

    @property
    def input_names(self) -> List[str]:
        return list(self._spec.names)

    def replay(self) -> Tensor:
        """One training step on the current static inputs; returns the static loss."""
        self._runner.replay()
        return self.static_loss

    def __call__(self, *args, **kwargs) -> Tensor:
        """Validate and copy the batch in, then one training step (forward, loss, backward,
        optimizer step) by replaying the graph. Returns the loss: a static tensor that the next
        call overwrites (``.clone()`` or ``.item()`` it to keep it)."""
        _copy_into(self.static_inputs, self._spec.flatten(args, kwargs))
        return self.replay()


def capture_train_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, loss_fn: Callable[[Any], Tensor],
                       *example_args, warmup: int = 3, **example_kwargs) -> GraphedTrainStep:
    """Capture one fixed-size training step into a CUDA graph: ``loss_fn(model(*example_args,
    **example_kwargs))``, its backward and ``optimizer.step()``; each call copies a new batch of
    the same shapes in and replays it. For HPTR::

        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, capturable=True, fused=True)
        train = hptr.graphs.capture_train_step(model.train(), opt, lambda out: my_loss(out, target), **batch)
        for batch in loader:                      # padded to the captured sizes
            loss = train(**batch)                 # static: clone it to keep it

    The eager step is bound by the host (~2300-3300 small launches for the WOMD model: 90-115 ms a
    step on the H100 machine of session 34); a replay launches none of them (10.9 ms for the
    triton backend, 17.8 for the reference, bf16, 64 agents, H100). ``fused=True``: the foreach
    capturable AdamW raises its bias corrections one parameter at a time, two launches each
    (1.7 ms of that step in the graph).

    What the capture fixes and what it does not:

    * the ``warmup`` runs (>= 1, on a side stream) are real training steps on the example batch:
      they initialise the optimizer's state, cuBLAS and Triton (compilation, autotuning);
    * the optimizer must be capturable (``capturable=True`` for Adam / AdamW; ``ValueError``
      otherwise); its learning rate and other hyper-parameters are the capture's (a scheduler
      must write them into tensors in place, or capture again);
    * gradients: set to None before the capture, then written by every replay into the graph's
      memory (``p.grad`` is that static tensor between calls); no gradient accumulation;
    * dropout (``nn.Dropout`` and the KNARPE kernels' attention dropout) draws new masks on
      every replay (the CUDA generator's graph-safe offsets, and a seed drawn on the device);
    * under ``torch.autocast`` at capture time the graph computes in that dtype on every replay;
    * the model's parameters are updated in place by the replayed ``optimizer.step()``: the
      same model can also be evaluated eagerly between calls (``model.eval()`` then
      ``model.train()`` again: the mode is read at capture time only).

    ``loss_fn`` must return a one-element tensor that requires grad. CPU tensors cannot be
    captured (``ValueError`` naming the first).
    """
    return GraphedTrainStep(model, optimizer, loss_fn, example_args, example_kwargs, warmup=warmup)
