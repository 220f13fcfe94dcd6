"""hptr.stream: a session encodes the map once; each step equals a full forward.

Run from the repository root: ``python -m pytest tests/test_hptr_stream.py``.
"""

from __future__ import annotations

import pytest
import torch

import hptr
from helpers import fresh_seed, generator
from test_hptr_model import MAP_KEYS, SMALL, STEP_KEYS, make_inputs, small_model


def _new_step_inputs(inputs, seed):
    """Same map, new agent and light states (moved poses, new attributes and validity)."""
    g = generator(seed)
    out = dict(inputs)
    out["agent_pose"] = inputs["agent_pose"] + torch.randn(inputs["agent_pose"].shape, generator=g)
    out["agent_attr"] = torch.randn(inputs["agent_attr"].shape, generator=g)
    out["agent_valid"] = torch.rand(inputs["agent_valid"].shape, generator=g) < 0.7
    out["tl_attr"] = torch.randn(inputs["tl_attr"].shape, generator=g)
    out["tl_valid"] = torch.rand(inputs["tl_valid"].shape, generator=g) < 0.7
    return out


def test_steps_equal_full_forward():
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed, B=2)
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
        cached = [t.clone() for t in (session.map.emb, *session.map.knn, *session.map.context_anchor)]
        for step in range(3):
            x = inputs if step == 0 else _new_step_inputs(inputs, seed + step)
            got = session.step(*(x[k] for k in STEP_KEYS))
            want = model(**x)
            for a, b in zip(got, want):
                assert a.shape == b.shape and torch.equal(a, b), f"step {step} (seed {seed})"
        # the session is read, never written
        now = (session.map.emb, *session.map.knn, *session.map.context_anchor)
        assert all(torch.equal(a, b) for a, b in zip(cached, now))


def test_steps_do_not_touch_the_map_encoder():
    model = small_model(0)
    inputs = make_inputs(0)
    calls = {"map": 0, "intra_map": 0}
    model.map_encoder.register_forward_hook(lambda *a: calls.__setitem__("map", calls["map"] + 1))
    for layer in model.intra_map:
        layer.register_forward_hook(lambda *a: calls.__setitem__("intra_map", calls["intra_map"] + 1))
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
        assert calls == {"map": 1, "intra_map": len(model.intra_map)}
        for step in range(2):
            session.step(*(_new_step_inputs(inputs, step)[k] for k in STEP_KEYS))
    assert calls == {"map": 1, "intra_map": len(model.intra_map)}
    assert session.map.knn[0].shape == (2, inputs["map_valid"].shape[1], model.k_map)


def test_step_checks_its_inputs():
    model = small_model(0)
    inputs = make_inputs(0, B=2)
    session = model.stream(*(inputs[k] for k in MAP_KEYS))
    one = make_inputs(1, B=1)
    with pytest.raises(ValueError, match="agent_valid"):  # batch differs from the map's
        session.step(*(one[k] for k in STEP_KEYS))
    bad = dict(inputs, tl_pose=inputs["tl_pose"][..., :2])
    with pytest.raises(ValueError, match="tl_pose"):
        session.step(*(bad[k] for k in STEP_KEYS))
    with pytest.raises(TypeError, match="map_valid"):
        model.stream(inputs["map_valid"].float(), inputs["map_attr"], inputs["map_pose"])


def test_step_traces_as_one_graph():
    """No host syncs, .item() or value-dependent Python branches in a step: dynamo traces it whole.

    (A graph break is what such code causes; a CUDA graph capture needs the same property.)
    The knarpe_kernels dispatcher's debug-logging check is told to dynamo as a logging call.
    """
    dynamo = pytest.importorskip("torch._dynamo")
    import knarpe_kernels.dispatch as dispatch

    one_layer = dict(n_intra_map_layers=1, n_enhance_tl_layers=1, n_enhance_agent_layers=1, n_anchor_layers=1)
    model = hptr.HPTR(**{**SMALL, **one_layer}).eval()  # fewer layers, a shorter trace
    inputs = make_inputs(0)
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
        args = [inputs[k] for k in STEP_KEYS]
        want = session.step(*args)
        ignore = set(dynamo.config.ignore_logging_functions) | {dispatch.logger.isEnabledFor}
        with dynamo.config.patch(ignore_logging_functions=ignore):
            dynamo.reset()
            got = torch.compile(session.step, backend="eager", fullgraph=True)(*args)
        dynamo.reset()
    # eager inference adds the feed-forward residual inside its GEMM (one rounding fewer), a
    # trace leaves the sum to the compiler: equal to fp32 rounding
    assert all(torch.equal(a, b) if not a.is_floating_point() else torch.allclose(a, b, rtol=1e-5, atol=1e-5)
               for a, b in zip(got, want))
