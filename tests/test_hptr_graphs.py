"""hptr.graphs: CUDA-graph capture of the streaming step and of a KnarpeAttention call.

On CPU: the CPU error path, and the whole copy-in / replay / static-output / validation logic
with the CUDA graph replaced by an eager stand-in (``EagerRunner``: replay re-runs the captured
call on the static inputs and copies the results into the static outputs, which is what a graph
replay does to memory). With CUDA: replay == eager for new inputs, for both backends, fp32 and
bf16 autocast (also after the capturing autocast context has exited), and for a KnarpeAttention
call. Run from the repository root: ``python -m pytest tests/test_hptr_graphs.py``.
"""

from __future__ import annotations

import contextlib
import os

import pytest
import torch
import torch.utils._pytree as pytree
from torch.nn.utils import parameters_to_vector

import hptr
import hptr.graphs as graphs
from helpers import fresh_seed, generator, rel_err
from knarpe_kernels import KnarpeAttention, gc_paused
from test_hptr_model import MAP_KEYS, SMALL, STEP_KEYS, make_inputs, small_model
from test_hptr_stream import _new_step_inputs

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="CUDA graphs need a CUDA device")


def test_step_args_are_the_session_step_order():
    assert graphs.STEP_ARGS == STEP_KEYS


# ----------------------------------------------------------------------------------------------
# CPU: the error path
def test_capture_step_refuses_cpu_tensors():
    model = small_model(0)
    inputs = make_inputs(0)
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
    step = {k: inputs[k] for k in STEP_KEYS}
    with pytest.raises(ValueError, match=r"agent_valid is on cpu.*CUDA graphs"):
        graphs.capture_step(session, step)
    with pytest.raises(ValueError, match=r"agent_valid is on cpu"):
        hptr.graphs.capture_step(session, **step)
    with pytest.raises(ValueError, match=r"agent_valid is on cpu"):
        graphs.capture_step(session, [step[k] for k in STEP_KEYS])


def test_capture_refuses_cpu_tensors():
    attn = KnarpeAttention(32, 2).eval()
    q, pose = torch.randn(1, 8, 32), torch.randn(1, 8, 3)
    with pytest.raises(ValueError, match=r"args\[0\] is on cpu.*CUDA"):
        graphs.capture(attn, q, q, pose, pose, 4)
    with pytest.raises(ValueError, match="no tensor input"):
        graphs.capture(lambda: None)


def test_capture_step_argument_errors():
    model = small_model(0)
    inputs = make_inputs(0)
    session = model.stream(*(inputs[k] for k in MAP_KEYS))
    step = {k: inputs[k] for k in STEP_KEYS}
    with pytest.raises(TypeError, match="StreamSession"):
        graphs.capture_step(model, step)
    with pytest.raises(TypeError, match="missing step input"):
        graphs.capture_step(session, {k: step[k] for k in STEP_KEYS[:-1]})
    with pytest.raises(TypeError, match="unexpected step input 'map_pose'"):
        graphs.capture_step(session, dict(step, map_pose=inputs["map_pose"]))
    with pytest.raises(TypeError, match="agent_pose must be a tensor"):
        graphs.capture_step(session, dict(step, agent_pose=[0.0]))


# ----------------------------------------------------------------------------------------------
# CPU: the plumbing, with an eager stand-in for the graph
class EagerRunner:
    """Replays by re-running the call on the static inputs and copying into the static outputs."""

    instances = []

    def __init__(self, device, warmup, pool=None):
        self.warmup, self.replays = warmup, 0
        EagerRunner.instances.append(self)

    def capture(self, run, context):
        self.run, self.context = run, context
        with context():
            for _ in range(self.warmup):
                run()
            self.out = run()
        return self.out

    def replay(self):
        self.replays += 1
        statics = pytree.tree_leaves(self.out)
        # a graph writes its outputs' memory whatever the mode; eager copies into inference tensors need it
        with torch.inference_mode(any(t.is_inference() for t in statics)), self.context():
            new = self.run()
            for static, fresh in zip(statics, pytree.tree_leaves(new)):
                static.copy_(fresh)

    def pool(self):
        return "pool-handle"


@pytest.fixture
def eager_graphs(monkeypatch):
    """hptr.graphs with the CUDA parts replaced: captures CPU tensors with EagerRunner."""

    def check(named):
        if not named:
            raise ValueError("nothing to capture on a device: the call has no tensor input")
        return named[0][1].device

    EagerRunner.instances.clear()
    monkeypatch.setattr(graphs, "_check_capture_device", check)
    monkeypatch.setattr(graphs, "_new_runner", EagerRunner)
    return graphs


def _session_and_step(seed, B=2):
    model = small_model(seed)
    inputs = make_inputs(seed, B=B)
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
    return model, inputs, session, {k: inputs[k] for k in STEP_KEYS}


def test_replay_equals_eager_on_new_inputs(eager_graphs):
    seed = fresh_seed()
    model, inputs, session, step = _session_and_step(seed)
    graphed = eager_graphs.capture_step(session, step, warmup=2)
    runner = EagerRunner.instances[-1]
    assert runner.warmup == 2 and runner.replays == 1  # one replay at capture fills the outputs
    with torch.no_grad():
        want0 = session.step(**step)
    for a, b in zip(graphed.static_outputs, want0):
        assert torch.equal(a, b), f"seed {seed}"
    for i in range(3):
        new = _new_step_inputs(inputs, seed + 1 + i)
        got = graphed(**{k: new[k] for k in STEP_KEYS})
        with torch.no_grad():
            want = session.step(*(new[k] for k in STEP_KEYS))
        assert got is graphed.static_outputs
        for a, b in zip(got, want):
            assert a.shape == b.shape and torch.equal(a, b), f"call {i} (seed {seed})"
    # positional, a mapping, and keyword arguments all bind the same way
    new = _new_step_inputs(inputs, seed + 10)
    by_name = [t.clone() for t in graphed(**{k: new[k] for k in STEP_KEYS})]
    for got in (graphed(*(new[k] for k in STEP_KEYS)), graphed({k: new[k] for k in STEP_KEYS})):
        assert all(torch.equal(a, b) for a, b in zip(got, by_name))


def test_outputs_are_overwritten_unless_cloned(eager_graphs):
    seed = fresh_seed()
    model, inputs, session, step = _session_and_step(seed)
    graphed = eager_graphs.capture_step(session, step)
    a = _new_step_inputs(inputs, seed + 1)
    b = _new_step_inputs(inputs, seed + 2)
    out_a = graphed(**{k: a[k] for k in STEP_KEYS})
    kept_a = graphed(**{k: a[k] for k in STEP_KEYS}, clone=True)
    assert kept_a[2] is not out_a[2] and torch.equal(kept_a[2], out_a[2])
    snapshot = out_a[2].clone()
    out_b = graphed(**{k: b[k] for k in STEP_KEYS})
    assert out_b[2] is out_a[2]  # the same static tensor ...
    assert not torch.equal(out_a[2], snapshot)  # ... now holding b's result
    assert torch.equal(kept_a[2], snapshot)  # the clone kept a's
    # clone=True at capture makes copies the default; clone=False per call overrides it
    graphed2 = eager_graphs.capture_step(session, step, clone=True)
    r1, r2 = graphed2(**step), graphed2(**step)
    assert r1[2] is not r2[2] and r1[2] is not graphed2.static_outputs[2]
    assert graphed2(**step, clone=False)[2] is graphed2.static_outputs[2]


def test_the_callers_inputs_and_session_are_not_aliased(eager_graphs):
    seed = fresh_seed()
    model, inputs, session, step = _session_and_step(seed)
    graphed = eager_graphs.capture_step(session, step)
    for name, t in graphed.static_step_inputs.items():
        assert t.data_ptr() != step[name].data_ptr() and torch.equal(t, step[name]), name
    assert graphed.session is not session
    assert graphed.session.map.emb.data_ptr() != session.map.emb.data_ptr()
    before = step["agent_attr"].clone()
    graphed(**{k: _new_step_inputs(inputs, seed + 1)[k] for k in STEP_KEYS})
    assert torch.equal(step["agent_attr"], before)  # the example inputs were copied, never written


def test_capture_under_inference_mode_then_call_outside(eager_graphs):
    seed = fresh_seed()
    model = small_model(seed)
    inputs = make_inputs(seed)
    with torch.inference_mode():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
        step = {k: inputs[k].clone() for k in STEP_KEYS}  # inference tensors
        graphed = eager_graphs.capture_step(session, step)
        graphed.set_map(session)
    assert not any(t.is_inference() for t in graphed.static_step_inputs.values())
    new = _new_step_inputs(inputs, seed + 1)
    got = graphed(**{k: new[k] for k in STEP_KEYS})  # outside inference mode: copies into normal tensors
    with torch.no_grad():
        want = session.step(*(new[k] for k in STEP_KEYS))
    assert all(torch.equal(a, b) for a, b in zip(got, want)), f"seed {seed}"


def test_static_inputs_can_be_written_directly(eager_graphs):
    seed = fresh_seed()
    model, inputs, session, step = _session_and_step(seed)
    graphed = eager_graphs.capture_step(session, step)
    new = _new_step_inputs(inputs, seed + 1)
    for name, buf in graphed.static_step_inputs.items():
        buf.copy_(new[name])
    got = [t.clone() for t in graphed.replay()]
    with torch.no_grad():
        want = session.step(*(new[k] for k in STEP_KEYS))
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    # passing the static buffers themselves is a no-copy call
    got2 = graphed(**graphed.static_step_inputs)
    assert all(torch.equal(a, b) for a, b in zip(got2, want))


@pytest.mark.parametrize("name, bad, match", [
    ("agent_attr", lambda t: t[:, :-1], r"agent_attr has shape \[2, 4, 4, 29\] but the graph was captured with "
                                        r"\[2, 5, 4, 29\]"),
    ("agent_pose", lambda t: t.double(), r"agent_pose has dtype torch.float64 but .* torch.float32"),
    ("tl_valid", lambda t: t.float(), r"tl_valid has dtype torch.float32 but .* torch.bool"),
    ("agent_type", lambda t: t.float(), r"agent_type has dtype torch.float32 but .* torch.bool"),
    ("tl_pose", lambda t: torch.empty(t.shape, device="meta"), r"tl_pose is on meta but the graph was captured on cpu"),
    ("tl_attr", lambda t: t.numpy(), r"tl_attr must be a tensor of shape"),
    ("agent_valid", lambda t: t[:1], r"agent_valid has shape"),
])
def test_new_inputs_are_checked_by_name(eager_graphs, name, bad, match):
    model, inputs, session, step = _session_and_step(0)
    graphed = eager_graphs.capture_step(session, step)
    replays = EagerRunner.instances[-1].replays
    with pytest.raises(ValueError, match=match):
        graphed(**dict(step, **{name: bad(step[name])}))
    assert EagerRunner.instances[-1].replays == replays  # nothing replayed


def test_call_binding_errors(eager_graphs):
    model, inputs, session, step = _session_and_step(0)
    graphed = eager_graphs.capture_step(session, step)
    with pytest.raises(TypeError, match="missing step input"):
        graphed(**{k: step[k] for k in STEP_KEYS[1:]})
    with pytest.raises(TypeError, match="unexpected step input 'map_valid'"):
        graphed(**step, map_valid=inputs["map_valid"])
    with pytest.raises(TypeError, match="given twice"):
        graphed(step["agent_valid"], **step)
    with pytest.raises(ValueError, match="warmup"):
        eager_graphs.capture_step(session, step, warmup=0)


def test_set_map(eager_graphs):
    seed = fresh_seed()
    model, inputs, session, step = _session_and_step(seed)
    other = make_inputs(seed + 1, B=2)  # a new map of the same shapes
    with torch.no_grad():
        session2 = model.stream(*(other[k] for k in MAP_KEYS))
        want = session2.step(**step)
    graphed = eager_graphs.capture_step(session, step)
    first = [t.clone() for t in graphed(**step)]
    graphed.set_map(session2)
    got = graphed(**step)
    assert all(torch.equal(a, b) for a, b in zip(got, want)), f"seed {seed}"
    assert not torch.equal(first[2], got[2])
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(session.step(**step), first))  # the caller's session untouched
    small = make_inputs(seed, B=2, M=7)
    with torch.no_grad():
        session3 = model.stream(*(small[k] for k in MAP_KEYS))
    with pytest.raises(ValueError, match=r"map\.emb has shape"):
        graphed.set_map(session3.map)
    with pytest.raises(TypeError, match="MapEncoding"):
        graphed.set_map(small)


def test_generic_capture_of_a_knarpe_call(eager_graphs):
    seed = fresh_seed()
    g = generator(seed)
    attn = KnarpeAttention(32, 2, backend="reference").eval()

    def scene():
        q, kv = torch.randn(2, 7, 32, generator=g), torch.randn(2, 9, 32, generator=g)
        qp, kvp = torch.randn(2, 7, 3, generator=g) * 5, torch.randn(2, 9, 3, generator=g) * 5
        inv = torch.rand(2, 9, generator=g) < 0.2
        return q, kv, qp, kvp, inv

    q, kv, qp, kvp, inv = scene()
    graphed = eager_graphs.capture(attn, q, kv, qp, kvp, 4, kv_invalid=inv, return_knn=True)
    assert graphed.input_names == ["args[0]", "args[1]", "args[2]", "args[3]", "args[4]", "kv_invalid",
                                   "return_knn"]
    for _ in range(2):
        q, kv, qp, kvp, inv = scene()
        out, (idx, masked) = graphed(q, kv, qp, kvp, 4, kv_invalid=inv, return_knn=True)
        with torch.no_grad():
            want, (widx, wmasked) = attn(q, kv, qp, kvp, 4, kv_invalid=inv, return_knn=True)
        assert torch.equal(out, want) and torch.equal(idx, widx) and torch.equal(masked, wmasked), f"seed {seed}"
    with pytest.raises(ValueError, match=r"args\[4\] = 5 but the graph was captured with 4"):
        graphed(q, kv, qp, kvp, 5, kv_invalid=inv, return_knn=True)
    with pytest.raises(ValueError, match=r"args\[1\] has shape"):
        graphed(q, kv[:, :-1], qp, kvp, 4, kv_invalid=inv, return_knn=True)
    with pytest.raises(TypeError, match="keyword arguments differ"):
        graphed(q, kv, qp, kvp, 4, return_knn=True)
    with pytest.raises(TypeError, match="positional"):
        graphed(q, kv, qp, kvp, kv_invalid=inv, return_knn=True)
    # nested tensors (a reused selection) are static inputs too, named by their path
    graphed2 = eager_graphs.capture(attn, q, kv, qp, kvp, knn=(idx.clone(), masked.clone()))
    assert "knn[0]" in graphed2.input_names and "knn[1]" in graphed2.input_names
    with pytest.raises(ValueError, match=r"knn\[1\] has dtype"):
        graphed2(q, kv, qp, kvp, knn=(idx, masked.int()))
    with pytest.raises(ValueError, match="knn has structure"):
        graphed2(q, kv, qp, kvp, knn=(idx, masked, masked))


def test_training_module_with_dropout_warns(eager_graphs):
    attn = KnarpeAttention(32, 2, dropout=0.1, backend="reference")  # training mode by default
    q, pose = torch.randn(1, 5, 32), torch.randn(1, 5, 3)
    with pytest.warns(UserWarning, match="training mode"):
        eager_graphs.capture(attn, q, q, pose, pose, 3)


# ----------------------------------------------------------------------------------------------
# the training step
def _train_loss(out):
    _, conf, pred = out
    return conf.float().square().mean() + pred.float().square().mean()


def _train_pair(seed, device="cpu", backend="reference"):
    """Two equal models in train mode (dropout 0: runs comparable step by step)."""
    torch.manual_seed(seed)
    a = hptr.HPTR(**{**SMALL, "backend": backend, "dropout": 0.0}).to(device).train()
    b = hptr.HPTR(**{**SMALL, "backend": backend, "dropout": 0.0}).to(device).train()
    b.load_state_dict(a.state_dict())
    return a, b


def _params_rel_err(a, b):
    return max(rel_err(p, q) for p, q in zip(a.parameters(), b.parameters()))


def _eager_train_step(model, opt, batch):
    opt.zero_grad(set_to_none=True)
    loss = _train_loss(model(**batch))
    loss.backward()
    opt.step()
    return loss.detach()


def test_train_step_replays_equal_eager_steps(eager_graphs):
    """Each call copies the batch in and runs forward, loss, backward and the optimizer step (the
    eager stand-in of a replay); the parameters follow eager training step by step. (The
    stand-in's capture is itself a step, as a graph capture is not: counted below.)"""
    seed = fresh_seed()
    graphed, eager = _train_pair(seed)
    batches = [make_inputs(seed + i) for i in range(3)]
    opt_g = torch.optim.SGD(graphed.parameters(), lr=1e-2, momentum=0.9)
    opt_e = torch.optim.SGD(eager.parameters(), lr=1e-2, momentum=0.9)

    train = eager_graphs.capture_train_step(graphed, opt_g, _train_loss, warmup=2, **batches[0])
    for _ in range(2 + 1):  # the warm-up steps, and the stand-in's capture
        _eager_train_step(eager, opt_e, batches[0])
    assert _params_rel_err(graphed, eager) <= 1e-6, f"seed={seed}"
    assert sorted(train.input_names) == sorted(batches[0]) and len(train.static_inputs) == len(batches[0])
    for batch in batches[1:]:
        loss = train(**batch)
        want = _eager_train_step(eager, opt_e, batch)
        assert loss is train.static_loss and rel_err(loss, want) <= 1e-6, f"seed={seed}"
        assert _params_rel_err(graphed, eager) <= 1e-6, f"seed={seed}"
    with pytest.raises(ValueError, match="agent_pose"):
        train(**{**batches[1], "agent_pose": batches[1]["agent_pose"][:, :2]})


def test_train_step_argument_errors(eager_graphs):
    model, _ = _train_pair(0)
    batch = make_inputs(0)
    sgd = torch.optim.SGD(model.parameters(), lr=1e-3)
    adamw = torch.optim.AdamW(model.parameters(), lr=1e-3)  # capturable=False
    with pytest.raises(ValueError, match=r"capturable=False.*capturable=True"):
        eager_graphs.capture_train_step(model, adamw, _train_loss, **batch)
    with pytest.raises(TypeError, match="optimizer must be a torch.optim.Optimizer"):
        eager_graphs.capture_train_step(model, object(), _train_loss, **batch)
    with pytest.raises(TypeError, match="loss_fn must be callable"):
        eager_graphs.capture_train_step(model, sgd, 3.0, **batch)
    with pytest.raises(ValueError, match="warmup must be an int >= 1"):
        eager_graphs.capture_train_step(model, sgd, _train_loss, warmup=0, **batch)
    with pytest.raises(ValueError, match="one-element tensor that requires grad"):
        eager_graphs.capture_train_step(model, sgd, lambda out: out[1], **batch)


def test_train_step_refuses_cpu_tensors():
    model, _ = _train_pair(0)
    sgd = torch.optim.SGD(model.parameters(), lr=1e-3)
    with pytest.raises(ValueError, match=r"agent_\w+ is on cpu.*CUDA graphs"):
        graphs.capture_train_step(model, sgd, _train_loss, **make_inputs(0))


@pytest.mark.skipif(os.environ.get("TRITON_INTERPRET") != "1", reason="counts through the Triton interpreter")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_capture_recomputes_no_weight_derived_tensor(precision):
    """Under capture (as hptr.graphs runs it) a streaming step launches what an eager step does:
    the KNARPE layers' casts and reordered weights and the Linear layers' autocast casts are read
    from their pins, not recomputed."""
    pytest.importorskip("triton")
    from benchmarks.host_time import count_step_launches

    eager = count_step_launches("triton", precision, capture=False)
    captured = count_step_launches("triton", precision, capture=True)
    assert captured["pins"] >= 7 * 10, captured  # ~7 per KNARPE call, 10 calls per step
    assert captured["launches"] == eager["launches"], (eager, captured)
    # no parameter is cast in a step, not even by autocast with its cache off (as in a capture)
    assert eager["weight_casts"] == captured["weight_casts"] == 0, (eager, captured)


# ----------------------------------------------------------------------------------------------
# CUDA: a real graph
def _cuda_session(seed, backend, B=2, A=5, M=12):
    torch.manual_seed(seed)
    model = hptr.HPTR(**{**SMALL, "backend": backend}).eval().cuda()
    inputs = {k: v.cuda() for k, v in make_inputs(seed, B=B, A=A, M=M).items()}
    with torch.no_grad():
        session = model.stream(*(inputs[k] for k in MAP_KEYS))
    return model, inputs, session


@needs_cuda
@pytest.mark.parametrize("backend", ["reference", "triton"])
def test_cuda_train_step_replays_equal_eager_steps(backend):
    """A real graph: AdamW (capturable), forward, loss, backward and step per replay; the loss,
    the gradients and the parameters follow eager training on the same batches (the capture
    itself runs no step).

    Why eps = 1e-6 and two parameter bounds: some gradients are zero in exact arithmetic (the
    attention's key bias: softmax ignores a shift shared by all keys), so both runs hold only
    rounding noise there (atomics: fp32 summation order differs), and AdamW at its default eps
    (1e-8) turns noise into +-lr steps of random sign (session 29, H200: parameter rel err 1e-3
    (reference) and 6e-3 (triton) per tensor). On the CPU, 1e-10 of gradient noise gives 8e-7
    over all parameters and 9e-5 in the worst tensor at eps = 1e-6."""
    seed = fresh_seed()
    graphed, eager = _train_pair(seed, "cuda", backend)
    batches = [{k: v.cuda() for k, v in make_inputs(seed + i).items()} for i in range(4)]
    opt_g = torch.optim.AdamW(graphed.parameters(), lr=1e-3, eps=1e-6, capturable=True)
    opt_e = torch.optim.AdamW(eager.parameters(), lr=1e-3, eps=1e-6, capturable=True)

    train = graphs.capture_train_step(graphed, opt_g, _train_loss, warmup=2, **batches[0])
    for _ in range(2):
        _eager_train_step(eager, opt_e, batches[0])
    params_g, params_e = list(graphed.parameters()), list(eager.parameters())
    for step, batch in enumerate(batches[1:]):
        loss = train(**batch).clone()
        want = _eager_train_step(eager, opt_e, batch)
        msg = f"[{backend} seed={seed} step {step}]"
        assert rel_err(loss, want) <= 1e-4, msg
        used = [(p, q) for p, q in zip(params_g, params_e) if q.grad is not None]  # (the anchors' unused RPE MLPs)
        assert all(p.grad is not None for p, _ in used), msg
        grads_g = parameters_to_vector(p.grad for p, _ in used)
        assert rel_err(grads_g, parameters_to_vector(q.grad for _, q in used)) <= 1e-4, msg
        assert rel_err(parameters_to_vector(params_g), parameters_to_vector(params_e)) <= 1e-5, msg
        assert _params_rel_err(graphed, eager) <= 1e-3, msg
        assert all(int(opt_g.state[p]["step"]) == int(opt_e.state[q]["step"]) == step + 3 for p, q in used), msg


@needs_cuda
@pytest.mark.parametrize("backend", ["reference", "triton"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_step_replay_equals_eager(backend, precision):
    seed = fresh_seed()
    model, inputs, session = _cuda_session(seed, backend)
    bound = 1e-5 if precision == "fp32" else 5e-3

    def autocast():
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=precision == "bf16")

    with autocast():
        graphed = graphs.capture_step(session, {k: inputs[k] for k in STEP_KEYS})
    assert graphed.autocast_dtype == (torch.bfloat16 if precision == "bf16" else None)
    junk = torch.randn(1 << 22, device="cuda")  # reuse of freed memory would show up
    for i in range(3):
        new = {k: v.cuda() for k, v in _new_step_inputs({k: v.cpu() for k, v in inputs.items()}, seed + i).items()}
        got = [t.clone() for t in graphed(**{k: new[k] for k in STEP_KEYS})]  # called outside autocast
        with torch.no_grad(), autocast():
            want = session.step(*(new[k] for k in STEP_KEYS))
        assert torch.equal(got[0], want[0])
        for a, b in zip(got[1:], want[1:]):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert rel_err(a, b) <= bound, f"{backend} {precision} call {i}: {rel_err(a, b):.2e} (seed {seed})"
    del junk


@needs_cuda
@pytest.mark.parametrize("backend", ["reference", "triton"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_selections_on_side_stream_equal_in_line(backend, precision, monkeypatch):
    """The step's neighbour selections on a side stream (hptr.model.SELECTIONS_ON_SIDE_STREAM)
    give bitwise the in-line results, eager and graphed: the same kernels on the same inputs, so
    any difference is a missing wait (a layer reading a selection before it is written) or
    memory reused too early (junk allocations between the calls would show it)."""
    seed = fresh_seed()
    model, inputs, session = _cuda_session(seed, backend, A=9, M=40)

    def autocast():
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=precision == "bf16")

    def run_both(side_stream):
        monkeypatch.setattr(hptr.model, "SELECTIONS_ON_SIDE_STREAM", side_stream)
        with autocast():
            graphed = graphs.capture_step(session, {k: inputs[k] for k in STEP_KEYS})
        out = []
        for i in range(3):
            new = {k: v.cuda() for k, v in _new_step_inputs({k: v.cpu() for k, v in inputs.items()}, seed + i).items()}
            junk = torch.randn(1 << 20, device="cuda")
            with torch.no_grad(), autocast():
                eager = [t.clone() for t in session.step(*(new[k] for k in STEP_KEYS))]
            del junk
            out.append((eager, [t.clone() for t in graphed(**{k: new[k] for k in STEP_KEYS})]))
        return out

    side, in_line = run_both(True), run_both(False)
    for i, ((eager_s, graph_s), (eager_l, graph_l)) in enumerate(zip(side, in_line)):
        for name, a, b in [("eager", eager_s, eager_l), ("graphed", graph_s, graph_l)]:
            assert all(torch.equal(x, y) for x, y in zip(a, b)), f"{backend} {precision} {name} call {i} (seed {seed})"


@needs_cuda
@pytest.mark.parametrize("backend", ["reference", "triton"])
def test_cuda_offline_forward_replay_equals_eager(backend):
    """The whole model on a fixed-size scene as one graph (bench_hptr's offline_graphed): the map
    encoding has no host synchronisation either."""
    seed = fresh_seed()
    model, inputs, _ = _cuda_session(seed, backend)
    graphed = graphs.capture(model, **inputs)
    for i in range(3):
        new = {k: v.cuda() for k, v in _new_step_inputs({k: v.cpu() for k, v in inputs.items()}, seed + i).items()}
        new["map_attr"] = new["map_attr"] + 0.1 * i  # a new map too
        got = graphed(**new, clone=True)
        with torch.no_grad():
            want = model(**new)
        assert torch.equal(got[0], want[0])
        for a, b in zip(got[1:], want[1:]):
            assert rel_err(a, b) <= 1e-5, f"{backend} call {i}: {rel_err(a, b):.2e} (seed {seed})"


@needs_cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_graph_sees_inplace_weight_updates(precision):
    """Plain weights are read by the graph; the KNARPE layers' derived tensors (casts, reordered
    and scaled weights) are pinned and refreshed before the replay. A replaced storage raises."""
    seed = fresh_seed()
    model, inputs, session = _cuda_session(seed, "triton")
    step = {k: inputs[k] for k in STEP_KEYS}
    bound = 1e-5 if precision == "fp32" else 5e-3

    def autocast():
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=precision == "bf16")

    with autocast():
        graphed = graphs.capture_step(session, step)
    assert len(graphed.derived_pins) > 0
    before = graphed(**step, clone=True)
    layer = model.anchor_decoder[-1].cross_attn
    with torch.no_grad():
        for p in [*model.trajectory_head.parameters(), layer.in_proj_weight, layer.in_proj_bias,
                  layer.out_proj_weight, *layer.mlp_rpe.parameters()]:
            p.mul_(1.5)
        with autocast():
            want = session.step(**step)
    got = graphed(**step)
    assert not torch.equal(before[2], got[2])
    assert rel_err(got[1], want[1]) <= bound and rel_err(got[2], want[2]) <= bound, f"seed {seed}"
    layer.in_proj_weight.data = layer.in_proj_weight.data.clone()
    with pytest.raises(RuntimeError, match="capture again"):
        graphed(**step)


@needs_cuda
@pytest.mark.parametrize("backend", ["reference", "triton"])
def test_cuda_knarpe_call_replay_equals_eager(backend):
    seed = fresh_seed()
    g = generator(seed)
    attn = KnarpeAttention(64, 2, backend=backend).eval().cuda()

    def scene():
        q = torch.randn(2, 33, 6, 64, generator=g).cuda()
        kv = torch.randn(2, 70, 64, generator=g).cuda()
        qp = (torch.randn(2, 33, 3, generator=g) * 20).cuda()
        kvp = (torch.randn(2, 70, 3, generator=g) * 20).cuda()
        inv = (torch.rand(2, 70, generator=g) < 0.1).cuda()
        return q, kv, qp, kvp, inv

    q, kv, qp, kvp, inv = scene()
    graphed = graphs.capture(attn, q, kv, qp, kvp, 24, kv_invalid=inv, dist_limit=30.0)
    for i in range(3):
        q, kv, qp, kvp, inv = scene()
        got = graphed(q, kv, qp, kvp, 24, kv_invalid=inv, dist_limit=30.0, clone=True)
        with torch.no_grad():
            want = attn(q, kv, qp, kvp, 24, kv_invalid=inv, dist_limit=30.0)
        assert rel_err(got, want) <= 1e-5, f"{backend} call {i}: {rel_err(got, want):.2e} (seed {seed})"
    with pytest.raises(ValueError, match=r"args\[0\] is on cpu but the graph was captured on cuda"):
        graphed(q.cpu(), kv, qp, kvp, 24, kv_invalid=inv, dist_limit=30.0)


# layers with few queries and long neighbour lists, at HPTR's widths: the cases whose layer
# captures in bench_forward / bench_backward failed on an H100 in session 32 (the capture
# invalidated) while the eager calls and the G = 1 bf16 captures ran
SPLIT_LAYERS = [
    # (id, G, queries, keys, k, autocast dtype)
    ("enhance-TL-fp32", 1, 40, 1024, 72, None),
    ("enhance-agent-fp32", 1, 64, 1064, 144, None),
    ("anchor-to-all-fp32", 6, 64, 1128, 360, None),
    ("anchor-to-all-bf16", 6, 64, 1128, 360, torch.bfloat16),
]


def _split_scene(g, G, M, N):
    shape_q = (1, M, G, 256) if G > 1 else (1, M, 256)
    return (torch.randn(*shape_q, generator=g).cuda(), torch.randn(1, N, 256, generator=g).cuda(),
            (torch.randn(1, M, 3, generator=g) * 30).cuda(), (torch.randn(1, N, 3, generator=g) * 30).cuda(),
            (torch.rand(1, N, generator=g) < 0.05).cuda())


def _raw_capture(fn, mode, before_capture=lambda: None):
    """torch.cuda.graph of ``fn`` after two warm-up calls on a side stream (as torch's docs do),
    both inside ``mode()``; returns (graph, the capture's outputs)."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side), mode():
        for _ in range(2):
            fn()
    torch.cuda.current_stream().wait_stream(side)
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    before_capture()
    with gc_paused(), mode(), torch.cuda.graph(graph):
        out = fn()
    return graph, out


@needs_cuda
@pytest.mark.parametrize("plans", ["graph_mode", "eager_plans"])
@pytest.mark.parametrize("layer_id,G,M,N,k,autocast_dtype", SPLIT_LAYERS, ids=[c[0] for c in SPLIT_LAYERS])
def test_cuda_layer_capture_with_split_lists_equals_eager(layer_id, G, M, N, k, autocast_dtype, plans, monkeypatch):
    """A raw capture (torch.cuda.graph after an eager warm-up) runs the eager launch plans; inside
    knarpe_kernels.graph_mode, warm-up and capture both split the lists. Either way the capture
    holds, and replays on new inputs equal eager calls. The capture's split counts are recorded."""
    from knarpe_kernels import graph_mode
    from knarpe_kernels.triton import attention_fwd

    seen = []
    real = attention_fwd.split_count
    monkeypatch.setattr(attention_fwd, "split_count", lambda *a: seen.append(real(*a)) or seen[-1])
    seed = fresh_seed()
    g = generator(seed)
    attn = KnarpeAttention(256, 4, backend="triton").eval().cuda()
    static = _split_scene(g, G, M, N)
    mode = graph_mode if plans == "graph_mode" else contextlib.nullcontext

    def call():
        q, kv, qp, kvp, inv = static
        with torch.no_grad(), torch.autocast("cuda", dtype=autocast_dtype or torch.bfloat16,
                                             enabled=autocast_dtype is not None, cache_enabled=False):
            return attn(q, kv, qp, kvp, k, kv_invalid=inv)

    graph, out = _raw_capture(call, mode, before_capture=seen.clear)
    splits = seen[0][0]
    assert (splits > 1) == (plans == "graph_mode"), f"{layer_id} {plans}: {seen}"
    bound = 1e-5 if autocast_dtype is None else 1e-2
    for i in range(2):
        for dst, src in zip(static, _split_scene(g, G, M, N)):
            dst.copy_(src)
        graph.replay()
        want = call()
        assert rel_err(out, want) <= bound, f"{layer_id} {plans} replay {i}: {rel_err(out, want):.2e} (seed {seed})"


@needs_cuda
@pytest.mark.parametrize("plans", ["graph_mode", "eager_plans"])
def test_cuda_layer_training_capture_with_split_lists_equals_eager(plans):
    """Forward and backward of a 40-query layer (k = 72, fp32) as one graph, as bench_backward's
    triton-graph row: the gradients of the inputs and parameters equal an eager step's."""
    from knarpe_kernels import graph_mode

    seed = fresh_seed()
    g = generator(seed)
    attn = KnarpeAttention(256, 4, backend="triton").cuda()
    q, kv, qp, kvp, inv = _split_scene(g, 1, 40, 1024)
    q.requires_grad_(True)
    kv.requires_grad_(True)
    params = [q, kv, *attn.parameters()]
    mode = graph_mode if plans == "graph_mode" else contextlib.nullcontext

    def step():
        out = attn(q, kv, qp, kvp, 72, kv_invalid=inv)
        return torch.autograd.grad((out * out).sum(), params)

    graph, grads = _raw_capture(step, mode)
    graph.replay()
    want = step()
    for i, (a, b) in enumerate(zip(grads, want)):
        assert rel_err(a, b) <= 1e-4, f"{plans} grad {i}: {rel_err(a, b):.2e} (seed {seed})"


def test_capture_contexts_enter_graph_mode(eager_graphs):
    """hptr.graphs runs the warm-up and the capture inside knarpe_kernels.graph_mode, so the
    capture launches only kernels the warm-up compiled and tuned (inference and training)."""
    from knarpe_kernels.dispatch import graph_mode_on

    seen = []
    attn = KnarpeAttention(32, 2, backend="reference").eval()
    g = generator(fresh_seed())
    q, kv = torch.randn(1, 5, 32, generator=g), torch.randn(1, 9, 32, generator=g)
    qp, kvp = torch.randn(1, 5, 3, generator=g), torch.randn(1, 9, 3, generator=g)

    def fn(*args):
        seen.append(graph_mode_on())
        return attn(*args, 4)

    graphed = eager_graphs.capture(fn, q, kv, qp, kvp, warmup=2)
    assert len(seen) >= 3 and all(seen) and not graph_mode_on()  # warm-up runs, capture (and replays)
    graphed(q, kv, qp, kvp)
    assert seen[-1] is True

    seen.clear()
    model, _ = _train_pair(fresh_seed())
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)

    def loss_fn(out):
        seen.append(graph_mode_on())
        return _train_loss(out)

    eager_graphs.capture_train_step(model, opt, loss_fn, warmup=2, **make_inputs(0))
    assert len(seen) >= 3 and all(seen) and not graph_mode_on()
