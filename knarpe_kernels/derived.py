"""Tensors derived from weights (casts, the internal channel order, the folded 1/sqrt(d_head)),
kept between calls, and their use inside CUDA graphs.

Eager inference: ``derived(weight, tag, make)`` returns ``make()`` cached on the weight, checked
against the weight's version and storage (in-place updates, ``.to()``, copies recompute). Saves
~10 small launches per KNARPE call. Nothing is kept while autograd tracks the weight (the derived
tensor is part of that call's graph), while torch.compile / export traces, or while a CUDA graph
captures (a tensor made then lives in the graph's pool).

CUDA graphs: a plain capture recomputes every derived tensor inside the graph, so that each
replay reads the weights themselves: ~7 launches per KNARPE call (~70 per HPTR streaming step).
Inside :func:`pinned_for_capture` the capture reads the cached tensors instead (made by the
warm-up runs before the capture) and records them as *pins*; :meth:`DerivedPins.refresh`,
called before every replay, recomputes a pin in place (same storage, which the graph reads)
when its weight was updated in place since, so in-place weight updates are still seen, and
raises when a weight's storage was replaced (a parameter swapped, the model moved or cast),
which no graph can follow. ``hptr.graphs`` does both for every graph it captures; a raw
``torch.cuda.graph`` capture can too::

    pins = DerivedPins()
    with gc_paused(), pinned_for_capture(pins), torch.cuda.graph(g):
        out = attn(q, kv, q_pose, kv_pose, 36)
    ...
    pins.refresh(); g.replay()

(``knarpe_kernels.graph_mode()`` around the warm-up and the capture adds the graphs' launch
plans, ``knarpe_kernels.gc_paused()`` keeps Python's cycle collector out of the capture;
docs/integration.md, "CUDA graphs".)
"""

from __future__ import annotations

import contextlib
import threading
import weakref
from typing import Callable, Dict, Hashable, Iterator, List, Optional, Tuple

import torch

from .dispatch import may_keep_tensors

# id(weight) -> (weakref of the weight, {tag: (stamps, tensor, weakrefs of the also tensors)}); the
# entry goes when the weight does (a WeakIdKeyDictionary did the same at ~4 us a lookup: it builds
# a key object every time, and an eager KNARPE call makes ~9 lookups)
_CACHE: Optional[Dict[int, Tuple["weakref.ref", Dict]]] = None
_ACTIVE = threading.local()  # .pins: the DerivedPins of this thread's capture, if any


def _stamp(weight: torch.Tensor) -> Tuple:
    return (weight._version, weight.data_ptr(), weight.device)


def tracked(*tensors: Optional[torch.Tensor]) -> bool:
    """Whether autograd records this call for any of ``tensors`` (None entries are skipped)."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def _caching_allowed(weight: torch.Tensor) -> bool:
    return may_keep_tensors(weight.device) and not tracked(weight)


def _stamps(weight: torch.Tensor, also: Tuple) -> Tuple:
    if not also:
        return (_stamp(weight),)
    return (_stamp(weight), *(None if t is None else _stamp(t) for t in also))


def _refs(also: Tuple) -> Tuple:
    return tuple(None if t is None else weakref.ref(t) for t in also)


def _valid(hit, weight: torch.Tensor, also: Tuple) -> bool:
    """A cache entry (stamps, tensor, refs) made from these very tensors at their current versions
    (the refs rule out a new tensor that reuses a freed one's id and memory)."""
    if hit is None or hit[0] != _stamps(weight, also):
        return False
    return not also or all((r is None) == (t is None) and (r is None or r() is t) for r, t in zip(hit[2], also))


def _per_weight(weight: torch.Tensor, create: bool = False) -> Optional[Dict]:
    """The weight's {tag: entry} of the cache (made when ``create``), or None."""
    global _CACHE
    if _CACHE is None:
        if not create:
            return None
        _CACHE = {}
    cache, key = _CACHE, id(weight)
    slot = cache.get(key)
    if slot is not None and slot[0]() is weight:
        return slot[1]
    if not create:
        return None

    def drop(ref, cache=cache, key=key):  # runs as the weight is freed, before its id can be reused
        if cache.get(key, (None,))[0] is ref:
            del cache[key]

    per_weight: Dict = {}
    cache[key] = (weakref.ref(weight, drop), per_weight)
    return per_weight


def _cached(weight: torch.Tensor, tag: Hashable, also: Tuple = ()) -> Optional[torch.Tensor]:
    per_weight = _per_weight(weight)
    hit = None if per_weight is None else per_weight.get(tag)
    return hit[1] if _valid(hit, weight, also) else None


def derived(weight: torch.Tensor, tag: Hashable, make: Callable[[], torch.Tensor],
            also: Tuple[Optional[torch.Tensor], ...] = ()) -> torch.Tensor:
    """``make()`` (a tensor computed from ``weight`` and the tensors ``also`` alone, never written
    by its users), cached on the weight per tag; under :func:`pinned_for_capture` the cached
    tensor, pinned. A tensor of ``also`` (None allowed) updated in place recomputes it too."""
    if also:  # the others' identities are part of the key (their versions are in the stamp)
        tag = (tag, *(None if t is None else id(t) for t in also))
    if not (_caching_allowed(weight) and all(t is None or _caching_allowed(t) for t in also)):
        # (a trace never reads the pins: it would guard on them)
        pins = None if torch.compiler.is_compiling() else getattr(_ACTIVE, "pins", None)
        if pins is not None and not tracked(weight, *also):
            hit = _cached(weight, tag, also)
            if hit is not None:
                pins.add(weight, tag, make, hit, also)
                return hit
        return make()
    per_weight = _per_weight(weight, create=True)  # by identity, dropped with the weight; never pickled
    hit = per_weight.get(tag)
    if _valid(hit, weight, also):
        return hit[1]
    out = make()
    per_weight[tag] = (_stamps(weight, also), out, _refs(also))
    return out


def clear_cache() -> None:
    """Drop every cached derived tensor, to free their memory (e.g. the bf16 copies of the weights
    that hptr's Linear layers keep for autocast inference); later calls recompute what they need.
    Graphs captured before keep reading, and refreshing, their own pins."""
    global _CACHE
    _CACHE = None


def _restamp_cache(weight: torch.Tensor, tag: Hashable, tensor: torch.Tensor, stamp: Tuple) -> None:
    """A refreshed pin that is also the eager cache's tensor is current again: eager calls reuse it."""
    per_weight = _per_weight(weight)
    if per_weight is not None and tag in per_weight and per_weight[tag][1] is tensor:
        per_weight[tag] = (stamp, tensor, per_weight[tag][2])


class DerivedPins:
    """The weight-derived tensors a captured CUDA graph reads (see the module docstring)."""

    def __init__(self) -> None:
        # (id(weight), tag) -> [weight, also, make, tensor, stamps when the tensor was made]
        self._entries: Dict[Tuple[int, Hashable], List] = {}
        # id -> [tensor, version, data_ptr] of every distinct weight: the cheap check of a call
        self._watch: Dict[int, List] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def tensors(self) -> List[Tuple[torch.Tensor, Callable[[], torch.Tensor]]]:
        """(pinned tensor, its make) pairs, in the order the capture read them."""
        return [(e[3], e[2]) for e in self._entries.values()]

    def add(self, weight: torch.Tensor, tag: Hashable, make: Callable[[], torch.Tensor],
            tensor: torch.Tensor, also: Tuple = ()) -> None:
        key = (id(weight), tag)
        entry = self._entries.get(key)
        if entry is not None and entry[3] is not tensor:
            raise RuntimeError(f"one capture read two different derived tensors for tag {tag!r} of one weight")
        if entry is None:
            self._entries[key] = [weight, tuple(also), make, tensor, _stamps(weight, also)]
            for t in (weight, *also):
                if t is not None and id(t) not in self._watch:
                    self._watch[id(t)] = [t, t._version, t.data_ptr()]

    def _unchanged(self) -> bool:
        return all(t._version == version and t.data_ptr() == ptr for t, version, ptr in self._watch.values())

    def refresh(self) -> int:
        """Recompute, in place, the pins whose weights changed in place since; returns how many.

        In the order the capture read them, so that a pin derived from another pin (a cast of
        the reordered weight) sees it refreshed. Raises RuntimeError when a weight's storage or
        device changed (the graph reads the old storage: capture again).
        """
        if self._unchanged():  # the usual call: ~0.2 us per weight on the host
            return 0
        refreshed = 0
        for (_, tag), entry in self._entries.items():
            weight, also, make, tensor, stamps = entry
            now = _stamps(weight, also)
            if now == stamps:
                continue
            for w, before, after in zip((weight, *also), stamps, now):
                if before is not None and after[1:] != before[1:]:
                    raise RuntimeError(
                        f"a weight of shape {list(w.shape)} read by this CUDA graph now has another storage "
                        f"or device than at capture (the parameter was replaced, or the model moved or cast): "
                        f"the graph would read the old one; capture again")
            if not also and tensor.untyped_storage().data_ptr() == weight.untyped_storage().data_ptr():
                entry[4] = now  # a view of the weight itself (a no-op cast): nothing to recompute
                _restamp_cache(weight, tag, tensor, now)
                continue
            with torch.no_grad(), torch.autocast(tensor.device.type, enabled=False):
                fresh = make()
                if fresh.shape != tensor.shape or fresh.dtype != tensor.dtype:
                    raise RuntimeError(f"a derived tensor of a weight of shape {list(weight.shape)} changed "
                                       f"shape or dtype since capture: capture again")
                tensor.copy_(fresh)
            entry[4] = now
            refreshed += 1
            _restamp_cache(weight, tag, tensor, now)
        for watched in self._watch.values():
            watched[1:] = [watched[0]._version, watched[0].data_ptr()]
        return refreshed


@contextlib.contextmanager
def pinned_for_capture(pins: DerivedPins) -> Iterator[DerivedPins]:
    """Within: derived tensors already cached are read (and pinned in ``pins``), not recomputed,
    where a CUDA-graph capture would otherwise recompute them."""
    if not isinstance(pins, DerivedPins):
        raise TypeError(f"pinned_for_capture needs a DerivedPins, got {type(pins).__name__}")
    outer = getattr(_ACTIVE, "pins", None)
    _ACTIVE.pins = pins
    try:
        yield pins
    finally:
        _ACTIVE.pins = outer


__all__ = ["derived", "tracked", "DerivedPins", "pinned_for_capture"]
