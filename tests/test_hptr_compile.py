"""The HPTR model under torch.compile with inductor (not only Dynamo's tracing): compiled equals eager.

Inductor generates its own kernels for everything but the KNARPE ops, so these tests compare
numbers, not graphs: within fp32 rounding of the eager model (inductor fuses and reorders
floating-point work). On the CPU inductor emits C++; the same properties hold on CUDA, where
``hptr.graphs.capture_step(compile=True)`` captures the compiled step (benchmarks/bench_hptr.py's
``stream_compiled_graphed``). Found this way (session 25, torch 2.13 CPU): inductor returned a
wrongly shaped, wrong result for scaled_dot_product_attention on 5-D transposed operands, which
the anchors' FullSelfAttention passed; it now passes 4-D ones.

Run from the repository root: ``python -m pytest tests/test_hptr_compile.py``.
"""

from __future__ import annotations

import pytest
import torch

import hptr
from helpers import fresh_seed, generator, rel_err
from hptr.layers import FullSelfAttention
from test_hptr_graphs import EagerRunner, eager_graphs  # noqa: F401  (the fixture)
from test_hptr_model import MAP_KEYS, SMALL, STEP_KEYS, make_inputs
from test_hptr_stream import _new_step_inputs

pytest.importorskip("torch._inductor")
ONE_LAYER_EACH = dict(n_intra_map_layers=1, n_enhance_tl_layers=1, n_enhance_agent_layers=1, n_anchor_layers=1)


@pytest.fixture(autouse=True)
def fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


@pytest.mark.parametrize("lead", [(5,), (2, 5)], ids=["3d", "4d"])
def test_full_self_attention_compiled_equals_eager(lead):
    """The anchors' self-attention among G = 6 tokens, inputs [*lead, G, D]."""
    seed = fresh_seed()
    torch.manual_seed(seed)
    attn = FullSelfAttention(32, 2).eval()
    x = torch.randn(*lead, 6, 32, generator=generator(seed))
    with torch.no_grad():
        want = attn(x)
        got = torch.compile(attn, fullgraph=True, dynamic=False)(x)
    assert got.shape == want.shape, f"seed {seed}"
    assert rel_err(got, want) <= 1e-5, f"seed {seed}"


COMPILE_ARGS = [("compile", True), ("frozen", {"options": {"freezing": True}})]


@pytest.mark.parametrize("compile_arg", [c for _, c in COMPILE_ARGS], ids=[i for i, _ in COMPILE_ARGS])
def test_capture_step_compiled_equals_eager(eager_graphs, compile_arg):  # noqa: F811
    """capture_step(compile=...): the step compiled by inductor (during the warm-up), replayed
    on new inputs, equals the eager step within fp32 rounding; a one-layer-each model. "frozen":
    inductor's freezing folds the weights (and so the KNARPE weight-derived tensors) into
    constants."""
    seed = fresh_seed()
    torch.manual_seed(seed)
    model = hptr.HPTR(**{**SMALL, **ONE_LAYER_EACH}).eval()
    inputs = make_inputs(seed, B=2)
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
    graphed = eager_graphs.capture_step(session, {k: inputs[k] for k in STEP_KEYS}, warmup=1, compile=compile_arg)
    assert graphed.compiled
    for i in range(2):
        new = _new_step_inputs(inputs, seed + 1 + i)
        got = graphed(**{k: new[k] for k in STEP_KEYS})
        with torch.no_grad():
            want = session.step(*(new[k] for k in STEP_KEYS))
        assert torch.equal(got[0], want[0]), f"valid, call {i} (seed {seed})"
        for name, a, b in zip(("conf", "pred"), got[1:], want[1:]):
            assert a.shape == b.shape and rel_err(a, b) <= 1e-5, f"{name}, call {i} (seed {seed})"


def test_capture_step_compile_argument_is_checked(eager_graphs):  # noqa: F811
    model = hptr.HPTR(**{**SMALL, **ONE_LAYER_EACH}).eval()
    inputs = make_inputs(0)
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
    step = {k: inputs[k] for k in STEP_KEYS}
    with pytest.raises(TypeError, match="compile must be a bool or a mapping"):
        eager_graphs.capture_step(session, step, compile="inductor")
    with pytest.raises(TypeError, match=r"unknown torch.compile argument\(s\) \['fulgraph'\]"):
        eager_graphs.capture_step(session, step, compile={"fulgraph": True})
    with pytest.raises(ValueError, match="reduce-overhead.*capture CUDA graphs itself"):
        eager_graphs.capture_step(session, step, compile={"mode": "reduce-overhead"})
    with pytest.raises(ValueError, match="backend 'cudagraphs' captures CUDA graphs itself"):
        eager_graphs.capture_step(session, step, compile={"backend": "cudagraphs"})
    assert not eager_graphs.capture_step(session, step, warmup=1).compiled


def test_training_step_compiled_equals_eager():
    """A training step of the model compiled whole (fullgraph, inductor: forward and backward
    through AOTAutograd), one layer of each kind, dropout off so both draw nothing: every
    parameter's gradient equals eager's within fp32 rounding. The layers' memory-saving forms
    (PointNet's in-place masks and ReLUs, its per-polyline pool term) go through the compiler too."""
    seed = fresh_seed()
    torch.manual_seed(seed)
    model = hptr.HPTR(**{**SMALL, **ONE_LAYER_EACH, "dropout": 0.0}).train()
    inputs = make_inputs(seed)

    def grads(net):
        model.zero_grad(set_to_none=True)
        _, conf, pred = net(**inputs)
        (conf.sum() + pred.sum()).backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    want = grads(model)
    got = grads(torch.compile(model, fullgraph=True, dynamic=False))
    assert got.keys() == want.keys() and len(want) > 100, f"seed {seed}"
    worst = max(want, key=lambda n: rel_err(got[n], want[n]))
    assert rel_err(got[worst], want[worst]) <= 1e-4, f"{worst}: {rel_err(got[worst], want[worst]):.2e}, seed {seed}"
