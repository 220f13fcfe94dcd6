"""KnarpeAttention(cuda_graphs=...): the module's own CUDA graphs of inference calls
(knarpe_kernels.graphed).

On the CPU the CUDA runner is replaced by one that runs the captured call again at every replay
and copies its result into the static outputs (as a graph writes them), and the device rule
accepts CPU tensors: that checks the signatures, the static inputs and their aliases, the
copies handed back, the eager fallbacks and the cache's bounds. The CUDA tests at the end
capture real graphs (and run the Triton kernels in them).
"""

from __future__ import annotations

import contextlib
import copy
import os
import pickle

import pytest
import torch
import torch.utils._pytree as pytree

import knarpe_kernels as kk
from knarpe_kernels import graphed
from helpers import fresh_seed, generator, load_params, make_params, make_scene, rel_err

D, H, K = 16, 2, 3


class ReplayingRunner:
    """Stands in for CudaGraphRunner on the CPU: capture = warm-up runs + one run; replay = the
    run again, its outputs copied into the captured ones."""

    instances = []

    def __init__(self, device, warmup, pool=None):
        self.warmup, self.replays, self.warmups, self.pool_handle = warmup, 0, 0, pool
        ReplayingRunner.instances.append(self)

    def capture(self, run, context, warmup_run=None):
        self.run, self.context = run, context
        with context():
            for _ in range(self.warmup):
                (warmup_run or run)()
                self.warmups += 1
            self.out = run()
        return self.out

    def replay(self):
        self.replays += 1
        with self.context():
            new = self.run()
        with torch.no_grad():
            for static, fresh in zip(pytree.tree_leaves(self.out), pytree.tree_leaves(new)):
                static.copy_(fresh)

    def pool(self):
        return ("pool of", id(self))


@pytest.fixture
def cpu_graphs(monkeypatch):
    ReplayingRunner.instances.clear()
    monkeypatch.setattr(graphed, "capturable_device", lambda device: None)
    monkeypatch.setattr(graphed, "new_runner", ReplayingRunner)
    return ReplayingRunner


def modules(seed, backend="reference", dtype=torch.float64, d_model=D, **kw):
    """A module with graphs and the same weights without, both in eval mode."""
    params = make_params(seed, d_model)
    with_graphs = kk.KnarpeAttention(d_model, H, backend=backend, **kw).to(dtype)
    kw.pop("cuda_graphs", None)
    plain = kk.KnarpeAttention(d_model, H, backend=backend, **kw).to(dtype)
    return load_params(with_graphs, params).eval(), load_params(plain, params).eval()


def scene(seed, d_model=D, **kw):
    kw.setdefault("kv_invalid_frac", 0.25)
    kw.setdefault("q_invalid_frac", 0.25)
    return make_scene(seed, D=d_model, **kw)


def args_of(sc):
    return (sc["q"], sc["kv"], sc["q_pose"], sc["kv_pose"])


def kwargs_of(sc):
    return {"kv_invalid": sc["kv_invalid"], "q_invalid": sc["q_invalid"]}


def test_second_call_captures_and_later_calls_replay_new_inputs(cpu_graphs):
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=True)
    scenes = [scene(seed + i, B=2, M=5, N=7) for i in range(4)]
    outs = []
    with torch.no_grad():
        for i, sc in enumerate(scenes):
            out = attn(*args_of(sc), K, **kwargs_of(sc))
            want = plain(*args_of(sc), K, **kwargs_of(sc))
            assert torch.equal(out, want), f"call {i} (seed {seed})"
            outs.append(out)
    assert attn.cuda_graphs.counts == {"eager": 1, "captures": 1, "replays": 2, "busy": 0, "evictions": 0}
    assert len(cpu_graphs.instances) == 1 and cpu_graphs.instances[0].replays == 3  # capture's + 2 calls
    assert cpu_graphs.instances[0].warmups == attn.cuda_graphs.warmup
    # each call handed back its own copy: the later replays did not overwrite the earlier results
    for i, sc in enumerate(scenes):
        with torch.no_grad():
            assert torch.equal(outs[i], plain(*args_of(sc), K, **kwargs_of(sc))), f"call {i} (seed {seed})"


def test_self_attention_keeps_its_aliases(cpu_graphs):
    """q is kv and q_invalid is kv_invalid stay so in the static inputs (self-attention projects once)."""
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=True)
    g = generator(seed)
    for i in range(3):
        x = torch.randn(1, 6, D, generator=g, dtype=torch.float64)
        pose = torch.randn(1, 6, 3, generator=g, dtype=torch.float64)
        pad = torch.rand(1, 6, generator=g) < 0.3
        with torch.no_grad():
            out = attn(x, x, pose, pose, K, kv_invalid=pad, q_invalid=pad)
            assert torch.equal(out, plain(x, x, pose, pose, K, kv_invalid=pad, q_invalid=pad)), f"call {i} (seed {seed})"
    (graph,) = attn.cuda_graphs._graphs.values()
    s = graph.static_inputs
    assert s[0] is s[1] and s[2] is s[3] and s[4] is s[5]
    assert sorted(i for _, slots in graph.copy_groups for i in slots) == [0, 2, 4]  # each tensor copied in once


@pytest.mark.parametrize("change", ["shape", "mask-absent", "k", "dist_limit", "return_knn", "knn", "strides", "aliases"])
def test_every_part_of_the_signature_gets_its_own_graph(cpu_graphs, change):
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=8)
    sc = scene(seed, B=2, M=7, N=7)

    def variant(base: bool):
        a, kw, k = list(args_of(sc)), kwargs_of(sc), K
        if base:
            return a, kw, k
        if change == "shape":
            a[0] = a[0][:, :4]
            a[2] = a[2][:, :4]
            kw["q_invalid"] = kw["q_invalid"][:, :4]
        elif change == "mask-absent":
            kw["kv_invalid"] = None
        elif change == "k":
            k = K + 1
        elif change == "dist_limit":
            kw["dist_limit"] = 3.0
        elif change == "return_knn":
            kw["return_knn"] = True
        elif change == "knn":
            kw["knn"] = kk.knn_select(a[2], a[3], K, kv_invalid=kw["kv_invalid"])
            k = None
        elif change == "strides":
            a[1] = a[1].transpose(0, 1).contiguous().transpose(0, 1)
        elif change == "aliases":  # self-attention: the same tensors, the same layouts as before
            a[1], a[3], kw["kv_invalid"] = a[0], a[2], kw["q_invalid"]
        return a, kw, k

    with torch.no_grad():
        for base in (True, True, False, False, True, False):
            a, kw, k = variant(base)
            got, want = attn(*a, k, **kw), plain(*a, k, **kw)
            for x, y in zip(pytree.tree_leaves(got), pytree.tree_leaves(want)):
                assert torch.equal(x, y), f"{change} base={base} (seed {seed})"
    counts = attn.cuda_graphs.counts  # the base signature and the changed one: a graph each
    assert len(attn.cuda_graphs) == 2 and counts["captures"] == 2 and counts["replays"] == 2, counts


def test_least_recently_used_graph_goes_first(cpu_graphs):
    seed = fresh_seed()
    attn, _ = modules(seed, cuda_graphs=2)
    scenes = {M: scene(seed, B=1, M=M, N=7) for M in (3, 4, 5)}
    with torch.no_grad():
        for M in (3, 3, 4, 4, 3, 5, 5):  # 5 arrives when 3 was used last: 4 goes
            attn(*args_of(scenes[M]), K, **kwargs_of(scenes[M]))
    graphs = attn.cuda_graphs
    assert graphs.counts == {"eager": 3, "captures": 3, "replays": 1, "busy": 0, "evictions": 1}
    kept = sorted(key[0][0][0][1] for key in graphs._graphs)  # q's shape [B, M, D]: M
    assert kept == [3, 5]
    graphs.clear()
    assert len(graphs) == 0


@pytest.mark.parametrize("why", ["training-off", "graph_mode", "option-off"])
def test_calls_that_stay_eager(cpu_graphs, why):
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=why != "option-off")
    sc = scene(seed, B=1, M=4, N=6)
    if why == "training-off":
        attn.cuda_graphs.training = False
    for _ in range(3):
        if why == "training-off":
            out = attn(*args_of(sc), K, **kwargs_of(sc))
            assert out.requires_grad
        elif why == "graph_mode":
            with torch.no_grad(), kk.graph_mode():
                attn(*args_of(sc), K, **kwargs_of(sc))
        else:
            with torch.no_grad():
                attn(*args_of(sc), K, **kwargs_of(sc))
    assert not cpu_graphs.instances
    if why == "option-off":
        assert attn.cuda_graphs is None and "cuda_graphs=False" in attn.why_not_graphed(sc["q"])
    else:
        assert attn.cuda_graphs.counts["eager"] == 0 and len(attn.cuda_graphs) == 0
    reason = attn.why_not_graphed(sc["q"])  # autograd on: a training call
    expect = {"training-off": "training=False", "graph_mode": None, "option-off": "cuda_graphs=False"}[why]
    assert (reason is None) if expect is None else (expect in reason)
    with torch.no_grad():  # inference calls still go through the graphs with training=False
        assert (attn.why_not_graphed(sc["q"]) is None) == (why != "option-off")


def test_dropout_in_eval_mode_is_graphed(cpu_graphs):
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=True, dropout=0.2)
    sc = scene(seed, B=1, M=4, N=6)
    with torch.no_grad():
        for _ in range(3):
            assert torch.equal(attn(*args_of(sc), K, **kwargs_of(sc)), plain(*args_of(sc), K, **kwargs_of(sc)))
    assert attn.cuda_graphs.counts["replays"] == 1


def test_real_device_rule_on_cpu():
    """Without the test's replacement, CPU calls stay eager and say why."""
    attn = kk.KnarpeAttention(D, H, backend="reference", cuda_graphs=True).eval()
    sc = scene(fresh_seed(), B=1, M=4, N=6, dtype=torch.float32)
    with torch.no_grad():
        for _ in range(3):
            attn(*args_of(sc), K, **kwargs_of(sc))
        assert "CUDA graphs capture CUDA work only" in attn.why_not_graphed(sc["q"])
    assert attn.cuda_graphs.counts == {"eager": 0, "captures": 0, "replays": 0, "busy": 0, "evictions": 0}


def test_weights_updated_in_place_are_read_and_replaced_weights_recapture(cpu_graphs):
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=True)
    sc = scene(seed, B=1, M=4, N=6)
    with torch.no_grad():
        for _ in range(2):
            attn(*args_of(sc), K, **kwargs_of(sc))
        other = make_params(seed + 1, D)
        load_params(attn, other)  # copy_ into the same storage
        load_params(plain, other)
        assert torch.equal(attn(*args_of(sc), K, **kwargs_of(sc)), plain(*args_of(sc), K, **kwargs_of(sc)))
        assert attn.cuda_graphs.counts["replays"] == 1
        attn.in_proj_weight = torch.nn.Parameter(attn.in_proj_weight.detach().clone())  # new storage
        for _ in range(2):
            assert torch.equal(attn(*args_of(sc), K, **kwargs_of(sc)), plain(*args_of(sc), K, **kwargs_of(sc)))
    assert attn.cuda_graphs.counts["captures"] == 2 and len(attn.cuda_graphs) == 2


def test_bad_input_still_raises_and_is_not_counted(cpu_graphs):
    seed = fresh_seed()
    attn, _ = modules(seed, cuda_graphs=True)
    sc = scene(seed, B=1, M=4, N=6)
    bad_pose = sc["q_pose"][..., :2]
    with torch.no_grad():
        for _ in range(3):
            with pytest.raises(ValueError, match="q_pose"):
                attn(sc["q"], sc["kv"], bad_pose, sc["kv_pose"], K)
            with pytest.raises((TypeError, ValueError), match="q"):
                attn(sc["q"].tolist(), sc["kv"], sc["q_pose"], sc["kv_pose"], K)
            with pytest.raises((TypeError, ValueError), match="k"):
                attn(*args_of(sc), "three")
    assert attn.cuda_graphs.counts["eager"] == 0 and not cpu_graphs.instances


def test_capture_failure_names_the_way_out(cpu_graphs, monkeypatch):
    seed = fresh_seed()
    attn, _ = modules(seed, cuda_graphs=True)
    sc = scene(seed, B=1, M=4, N=6)

    class Failing(ReplayingRunner):
        def capture(self, run, context, warmup_run=None):
            raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(graphed, "new_runner", Failing)
    with torch.no_grad():
        attn(*args_of(sc), K, **kwargs_of(sc))
        with pytest.raises(RuntimeError, match="cuda_graphs=False"):
            attn(*args_of(sc), K, **kwargs_of(sc))


def test_a_call_while_another_thread_captures_runs_eagerly(cpu_graphs, monkeypatch):
    """One capture at a time in the process (nn.DataParallel's threads, one per replica): a
    module reaching its capture while another thread is capturing runs that call eagerly, right,
    and captures at its next call."""
    import threading

    seed = fresh_seed()
    first, _ = modules(seed, cuda_graphs=True)
    second, plain = modules(seed + 1, cuda_graphs=True)
    sc = scene(seed, B=1, M=4, N=6)
    inside, release = threading.Event(), threading.Event()

    class HeldRunner(ReplayingRunner):
        def capture(self, run, context, warmup_run=None):
            if threading.current_thread() is not threading.main_thread():
                inside.set()
                assert release.wait(30)
            return super().capture(run, context, warmup_run)

    monkeypatch.setattr(graphed, "new_runner", HeldRunner)

    def two_calls():
        with torch.no_grad():
            for _ in range(2):
                first(*args_of(sc), K, **kwargs_of(sc))

    thread = threading.Thread(target=two_calls)
    thread.start()
    try:
        assert inside.wait(30)
        with torch.no_grad():
            for i in range(2):  # the second call would capture: the other thread holds the capture
                assert torch.equal(second(*args_of(sc), K, **kwargs_of(sc)), plain(*args_of(sc), K, **kwargs_of(sc)))
        assert second.cuda_graphs.counts == {"eager": 2, "captures": 0, "replays": 0, "busy": 0, "evictions": 0}
    finally:
        release.set()
        thread.join(30)
    assert first.cuda_graphs.counts["captures"] == 1
    with torch.no_grad():
        for i in range(2):
            assert torch.equal(second(*args_of(sc), K, **kwargs_of(sc)), plain(*args_of(sc), K, **kwargs_of(sc)))
    assert second.cuda_graphs.counts == {"eager": 2, "captures": 1, "replays": 1, "busy": 0, "evictions": 0}


def test_the_cuda_runner_captures_in_thread_local_mode(monkeypatch):
    """CudaGraphRunner's order of work with torch.cuda faked: warm-ups on a side stream, a sync,
    then the capture, in "thread_local" mode (another thread's CUDA calls, a DataLoader's
    pin-memory thread allocating pinned batches, must not invalidate a capture the module takes in
    the middle of a loop), with the pool it was given."""
    events = []

    class FakeStream:
        def wait_stream(self, other):
            events.append("wait")

    @contextlib.contextmanager
    def fake_graph(graph, pool=None, stream=None, capture_error_mode="global"):
        events.append(("capture", pool, capture_error_mode))
        yield

    class FakeGraph:
        def replay(self):
            events.append("replay")

    cuda = torch.cuda
    monkeypatch.setattr(cuda, "device", lambda device: contextlib.nullcontext())
    monkeypatch.setattr(cuda, "Stream", FakeStream)
    monkeypatch.setattr(cuda, "current_stream", FakeStream)
    monkeypatch.setattr(cuda, "stream", lambda s: contextlib.nullcontext())
    monkeypatch.setattr(cuda, "synchronize", lambda: events.append("sync"))
    monkeypatch.setattr(cuda, "CUDAGraph", FakeGraph)
    monkeypatch.setattr(cuda, "graph", fake_graph)
    runner = graphed.CudaGraphRunner(torch.device("cuda"), warmup=2, pool="the pool")
    out = runner.capture(lambda: events.append("run") or "static out", contextlib.nullcontext,
                         warmup_run=lambda: events.append("warm-up"))
    runner.replay()
    assert out == "static out"
    assert events == ["wait", "warm-up", "warm-up", "wait", "sync", ("capture", "the pool", "thread_local"), "run",
                      "replay"]


@pytest.mark.parametrize("value", ["yes", 0, -2, 1.5, None], ids=repr)
def test_cuda_graphs_argument_is_checked(value):
    with pytest.raises(ValueError, match="cuda_graphs"):
        kk.KnarpeAttention(D, H, cuda_graphs=value)


def test_cuda_graphs_argument_sets_the_bound():
    assert kk.KnarpeAttention(D, H, cuda_graphs=True).cuda_graphs.max_graphs == 4
    assert kk.KnarpeAttention(D, H, cuda_graphs=7).cuda_graphs.max_graphs == 7
    assert kk.KnarpeAttention(D, H).cuda_graphs is None
    assert "cuda_graphs=7" in repr(kk.KnarpeAttention(D, H, cuda_graphs=7))


def test_copies_and_pickles_start_without_graphs(cpu_graphs):
    seed = fresh_seed()
    attn, _ = modules(seed, cuda_graphs=3)
    sc = scene(seed, B=1, M=4, N=6)
    with torch.no_grad():
        for _ in range(2):
            attn(*args_of(sc), K, **kwargs_of(sc))
    assert len(attn.cuda_graphs) == 1
    for twin in (copy.deepcopy(attn), pickle.loads(pickle.dumps(attn))):
        assert twin.cuda_graphs.max_graphs == 3 and len(twin.cuda_graphs) == 0
        assert twin.cuda_graphs.counts["captures"] == 0
        assert torch.equal(twin.in_proj_weight, attn.in_proj_weight)


@pytest.mark.skipif(os.environ.get("TRITON_INTERPRET") != "1",
                    reason="the Triton kernels on CPU tensors need TRITON_INTERPRET=1 from the start")
def test_triton_kernels_replay_through_the_interpreter(cpu_graphs):
    """The triton backend inside the capture context (graph_mode's launch plans, pinned
    weight-derived tensors), replayed on new inputs, against the plain module."""
    seed = fresh_seed()
    attn, plain = modules(seed, backend="triton", dtype=torch.float32, d_model=32, cuda_graphs=True)
    for i in range(3):
        sc = scene(seed + i, d_model=32, B=1, M=5, N=9, dtype=torch.float32)
        with torch.no_grad():
            out = attn(*args_of(sc), K, **kwargs_of(sc))
            want = plain(*args_of(sc), K, **kwargs_of(sc))
        assert rel_err(out, want) <= 1e-5, f"call {i}: {rel_err(out, want):.2e} (seed {seed})"
    assert attn.cuda_graphs.counts["replays"] == 1 and cpu_graphs.instances[0].replays == 2


# ----------------------------------------------------------------------------------------------
# Training calls: a forward graph inside an autograd node, a backward graph for its backward


def training_modules(seed, **kw):
    """With graphs and without, same weights, both in training mode (dropout 0 unless given)."""
    attn, plain = modules(seed, cuda_graphs=True, **kw)
    return attn.train(), plain.train()


def leaf_inputs(sc, same=False):
    """q and kv as fresh leaves that require grad (kv is q for self-attention)."""
    q = sc["q"].detach().clone().requires_grad_(True)
    kv = q if same else sc["kv"].detach().clone().requires_grad_(True)
    return q, kv


def grads_of(module):
    return {n: (None if p.grad is None else p.grad.clone()) for n, p in module.named_parameters()}


def assert_same_grads(attn, plain, what, tol=1e-12):
    got, want = grads_of(attn), grads_of(plain)
    for name in want:
        assert (got[name] is None) == (want[name] is None), f"{name}: {what}"
        if want[name] is not None:
            assert rel_err(got[name], want[name]) <= tol, f"{name}: {rel_err(got[name], want[name]):.2e} {what}"


def test_training_calls_replay_a_forward_and_a_backward_graph(cpu_graphs):
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    for i in range(5):
        sc = scene(seed + i, B=2, M=5, N=7)
        g = torch.randn(2, 5, D, generator=generator(seed + 100 + i), dtype=torch.float64)
        (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
        out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        assert out.requires_grad and torch.equal(out, want), f"call {i} (seed {seed})"
        (out * g).sum().backward()
        (want * g).sum().backward()
        for name, a, b in (("q", q1, q2), ("kv", kv1, kv2)):
            assert rel_err(a.grad, b.grad) <= 1e-12, f"{name}.grad call {i} (seed {seed})"
        assert_same_grads(attn, plain, f"accumulated over calls 0..{i} (seed {seed})")  # .grad accumulates
    assert attn.cuda_graphs.counts == {"eager": 1, "captures": 1, "replays": 3, "busy": 0, "evictions": 0}
    forward_runner, backward_runner = cpu_graphs.instances
    assert forward_runner.warmups == attn.cuda_graphs.warmup and backward_runner.warmups == 0
    assert backward_runner.pool_handle == forward_runner.pool()  # one memory pool for both graphs
    assert forward_runner.replays == backward_runner.replays == 4  # the capturing call's and 3 more


def test_training_self_attention_and_grads_of_the_inputs_only(cpu_graphs):
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    for i in range(4):
        sc = scene(seed + i, B=1, M=6, N=6)
        x1, _ = leaf_inputs(sc, same=True)
        x2, _ = leaf_inputs(sc, same=True)
        pad = sc["q_invalid"]
        out = attn(x1, x1, sc["q_pose"], sc["q_pose"], K, kv_invalid=pad, q_invalid=pad)
        want = plain(x2, x2, sc["q_pose"], sc["q_pose"], K, kv_invalid=pad, q_invalid=pad)
        (gx1,) = torch.autograd.grad(out.square().sum(), x1)  # the parameters' .grad stay untouched
        (gx2,) = torch.autograd.grad(want.square().sum(), x2)
        assert rel_err(gx1, gx2) <= 1e-12, f"call {i} (seed {seed})"
    assert all(p.grad is None for p in attn.parameters())
    (graph,) = attn.cuda_graphs._graphs.values()
    assert isinstance(graph, graphed.TrainingGraphedCall) and graph.grad_slots == [0]
    assert attn.cuda_graphs.counts["replays"] == 2


def test_training_replays_hand_over_gradients_packed_by_kind(cpu_graphs):
    """A replay clones one buffer per kind and dtype: the parameters' gradients are views of one
    storage, the inputs' of another, and the next replay leaves the gradients handed over alone."""
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    params, handed = list(attn.parameters()), []
    for i in range(4):
        sc = scene(seed + i, B=2, M=5, N=7)
        (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
        out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        got = torch.autograd.grad(out.square().sum(), [q1, kv1, *params])
        expected = torch.autograd.grad(want.square().sum(), [q2, kv2, *plain.parameters()])
        handed.append((got, [g.clone() for g in got]))
        for j, (a, b) in enumerate(zip(got, expected)):
            assert rel_err(a, b) <= 1e-12, f"gradient {j}, call {i} (seed {seed})"
    assert attn.cuda_graphs.counts["replays"] == 2
    for got, _ in handed[2:]:  # the replays'
        storages = [g.untyped_storage().data_ptr() for g in got]
        assert len(set(storages[2:])) == 1, "the parameters' gradients share one buffer"
        assert storages[0] == storages[1] and storages[0] != storages[2], "the inputs' share another"
    for i, (got, kept) in enumerate(handed):
        assert all(torch.equal(a, b) for a, b in zip(got, kept)), f"call {i}'s gradients were overwritten"


def test_gradient_packing_round_trip():
    """Packing groups contiguous gradients by kind and dtype; a lone or non-contiguous one travels as itself."""
    g = torch.Generator().manual_seed(fresh_seed())
    grads = [torch.randn(3, 4, generator=g), torch.randn(5, generator=g), torch.randn(4, 3, generator=g).t(),
             torch.randn(2, 2, generator=g).double(), torch.randn(6, generator=g), torch.randn(2, 3, generator=g)]
    is_param = [False, True, True, True, True, False]
    packing = graphed._GradPacking(grads, is_param)
    packed = packing.pack(grads)
    assert len(packed) == 4  # inputs fp32 (0, 5), parameters fp32 (1, 4), the transposed one, the fp64 one
    assert packed[0].shape == (12 + 6,) and packed[1].shape == (5 + 6,)
    unpacked = packing.unpack([t.clone() for t in packed])
    for j, (a, b) in enumerate(zip(unpacked, grads)):
        assert a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b), f"gradient {j}"
    assert unpacked[2].stride() == grads[2].stride()


def accumulate_grad_leaves(outputs):
    """The leaves whose AccumulateGrad nodes the outputs' autograd graph reaches."""
    leaves, seen = [], set()
    stack = [o.grad_fn for o in outputs if o.grad_fn is not None]
    while stack:
        node = stack.pop()
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        if hasattr(node, "variable"):
            leaves.append(node.variable)
        stack.extend(next_node for next_node, _ in node.next_functions)
    return leaves


def test_training_graphs_differentiate_aliases_of_the_parameters(cpu_graphs):
    """The caller keeps the previous step's outputs (and so its autograd graph and the parameters'
    AccumulateGrad nodes) alive while the next call captures, and an optimizer updates the
    weights in place between steps: every step still equals the plain module's, and the captured
    graph reaches aliases of the parameters (same storage), never the parameters' own nodes (on
    CUDA those carry the stream of the eager call that made them, and the backward capture failed
    on it: session 44)."""
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    optimizers = [torch.optim.SGD(m.parameters(), lr=0.05) for m in (attn, plain)]
    held = []
    for i in range(5):
        sc = scene(seed + i, B=2, M=5, N=7)
        (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
        out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        assert torch.equal(out, want), f"call {i} (seed {seed})"
        out.square().sum().backward()
        want.square().sum().backward()
        assert rel_err(q1.grad, q2.grad) <= 1e-12 and rel_err(kv1.grad, kv2.grad) <= 1e-12, f"call {i}"
        assert_same_grads(attn, plain, f"call {i} (seed {seed})")
        for opt in optimizers:
            opt.step()
            opt.zero_grad(set_to_none=True)
        held.append((out, want))  # kept, as a loss kept for logging keeps its graph
    assert attn.cuda_graphs.counts["replays"] == 3
    captured = accumulate_grad_leaves(pytree.tree_leaves(cpu_graphs.instances[0].out))
    params = list(attn.parameters())
    assert not any(leaf is p for leaf in captured for p in params)
    assert {p.data_ptr() for p in params} <= {leaf.data_ptr() for leaf in captured}


@pytest.mark.parametrize("reentrant", [False, True], ids=["checkpoint", "checkpoint-reentrant"])
def test_training_under_activation_checkpointing(cpu_graphs, reentrant):
    """torch.utils.checkpoint around the module. Non-reentrant: its forward runs under saved-tensor
    hooks (what a call saves must go through them, and checkpoint checks the recomputation saves
    as much), so training calls stay eager there; so do calls inside a backward (the recomputation,
    which checkpoint may stop part-way). Reentrant: the forward runs without grad and replays an
    inference graph; the recomputation runs eagerly inside the backward. Gradients equal the
    plain module's, step after step (session 45: a capture inside the recomputation failed)."""
    from torch.utils.checkpoint import checkpoint

    seed = fresh_seed()
    attn, plain = training_modules(seed)
    for i in range(4):
        sc = scene(seed + i, B=2, M=5, N=7)
        outs = []
        for module in (attn, plain):
            q, kv = leaf_inputs(sc)

            def block(q, kv, module=module):
                return module(q, kv, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).tanh()

            out = checkpoint(block, q, kv, use_reentrant=reentrant)
            out.square().sum().backward()
            outs.append((out.detach(), q.grad, kv.grad))
        (o1, gq1, gkv1), (o2, gq2, gkv2) = outs
        assert torch.equal(o1, o2), f"step {i} (seed {seed})"
        assert rel_err(gq1, gq2) <= 1e-12 and rel_err(gkv1, gkv2) <= 1e-12, f"step {i} (seed {seed})"
        assert_same_grads(attn, plain, f"step {i} (seed {seed})")
    counts = attn.cuda_graphs.counts
    if reentrant:  # the no-grad forwards: eager, capture, replays
        assert counts == {"eager": 1, "captures": 1, "replays": 2, "busy": 0, "evictions": 0}, counts
    else:
        assert counts == {"eager": 0, "captures": 0, "replays": 0, "busy": 0, "evictions": 0}, counts
    sc = scene(seed, B=2, M=5, N=7)
    q, kv = leaf_inputs(sc)
    with torch.autograd.graph.save_on_cpu():
        assert "saved-tensor hooks" in attn.why_not_graphed(q)
    assert attn.why_not_graphed(q) is None


def test_training_under_distributed_data_parallel(cpu_graphs, tmp_path):
    """DistributedDataParallel (one gloo process): its reducer hooks the parameters' gradient
    accumulation, which the replays' gradients go through like eager ones; every step's gradients
    equal the plain module's and DDP finishes each reduction (it raises at the next forward if
    a parameter got no gradient)."""
    import torch.distributed as dist

    seed = fresh_seed()
    attn, plain = training_modules(seed)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", world_size=1, rank=0)
    try:
        ddp = torch.nn.parallel.DistributedDataParallel(attn)
        for i in range(5):
            sc = scene(seed + i, B=2, M=5, N=7)
            (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
            out = ddp(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
            want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
            out.square().sum().backward()
            want.square().sum().backward()
            assert_same_grads(attn, plain, f"step {i} (seed {seed})")
            for m in (attn, plain):
                m.zero_grad(set_to_none=True)
    finally:
        dist.destroy_process_group()
    assert attn.cuda_graphs.counts == {"eager": 1, "captures": 1, "replays": 3, "busy": 0, "evictions": 0}


def test_parametrized_weights_keep_calls_eager(cpu_graphs):
    """A parametrized weight (weight_norm and the like) is a new tensor at every access: such a
    module's calls stay eager, say why, and give the plain module's results and gradients."""
    import torch.nn.utils.parametrize as parametrize

    class Scaled(torch.nn.Module):
        def forward(self, w):
            return 0.5 * w

    seed = fresh_seed()
    attn, plain = training_modules(seed)
    for m in (attn, plain):
        parametrize.register_parametrization(m.mlp_rpe, "weight", Scaled())
    sc = scene(seed, B=2, M=5, N=7)
    for i in range(3):
        (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
        out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        assert torch.equal(out, want), f"call {i} (seed {seed})"
        out.square().sum().backward()
        want.square().sum().backward()
        assert_same_grads(attn, plain, f"call {i} (seed {seed})")
        with torch.no_grad():
            assert torch.equal(attn(*args_of(sc), K, **kwargs_of(sc)), plain(*args_of(sc), K, **kwargs_of(sc)))
    assert "parametrized" in attn.why_not_graphed(sc["q"])
    assert attn.cuda_graphs.counts == {"eager": 0, "captures": 0, "replays": 0, "busy": 0, "evictions": 0}


def test_calls_inside_torch_func_transforms_run_eagerly(cpu_graphs):
    """torch.func.grad wraps its inputs: such calls stay eager (and right), and the module's
    graphs are untouched."""
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    sc = scene(seed, B=1, M=5, N=7)

    def loss(module):
        return lambda q: module(q, sc["kv"], sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).square().sum()

    for _ in range(3):
        assert torch.equal(torch.func.grad(loss(attn))(sc["q"]), torch.func.grad(loss(plain))(sc["q"]))
    assert attn.cuda_graphs.counts == {"eager": 0, "captures": 0, "replays": 0, "busy": 0, "evictions": 0}


def test_a_second_call_before_the_backward_runs_eagerly(cpu_graphs):
    """A module called twice in one forward: the second call cannot replay (the first replay's
    saved tensors are in the graphs' memory until its backward), so it runs eagerly."""
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    scenes = [scene(seed + i, B=1, M=4, N=6) for i in range(2)]

    def step(module, twice):
        outs = []
        for sc in (scenes if twice else scenes[:1]):
            q, kv = leaf_inputs(sc)
            outs.append(module(q, kv, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)))
        sum((o * (j + 1)).sum() for j, o in enumerate(outs)).backward()

    for twice in (False, False, True, True, False):
        step(attn, twice)
        step(plain, twice)
        assert_same_grads(attn, plain, f"twice={twice} (seed {seed})")
    assert attn.cuda_graphs.counts == {"eager": 1, "captures": 1, "replays": 3, "busy": 2, "evictions": 0}


def test_outputs_dropped_without_a_backward_free_the_graphs(cpu_graphs):
    seed = fresh_seed()
    attn, _ = training_modules(seed)
    sc = scene(seed, B=1, M=4, N=6)
    for _ in range(2):
        attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum().backward()
    out = attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
    (graph,) = attn.cuda_graphs._graphs.values()
    assert graph.busy()
    del out  # its autograd node goes with it: no backward will come
    assert not graph.busy()
    attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum().backward()
    assert attn.cuda_graphs.counts["replays"] == 2 and attn.cuda_graphs.counts["busy"] == 0


def test_a_backward_after_a_later_replay_raises(cpu_graphs):
    """retain_graph=True, the module called again (a replay), then the first graph's second
    backward: its saved tensors were overwritten, so it raises instead of returning wrong grads."""
    seed = fresh_seed()
    attn, _ = training_modules(seed)
    sc = scene(seed, B=1, M=4, N=6)
    for _ in range(2):
        attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum().backward()
    loss = attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum()
    loss.backward(retain_graph=True)
    attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum().backward()
    with pytest.raises(RuntimeError, match="overwritten"):
        loss.backward()


def test_no_double_backward_through_a_replay(cpu_graphs):
    seed = fresh_seed()
    attn, _ = training_modules(seed)
    sc = scene(seed, B=1, M=4, N=6)
    for _ in range(2):
        attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum().backward()
    q, kv = leaf_inputs(sc)
    out = attn(q, kv, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
    (gq,) = torch.autograd.grad(out.square().sum(), q, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gq.sum().backward()


def test_frozen_parameters_get_no_grad_and_their_own_graphs(cpu_graphs):
    seed = fresh_seed()
    attn, plain = training_modules(seed)
    sc = scene(seed, B=1, M=4, N=6)
    for frozen in (False, False, False, True, True, True):
        for m in (attn, plain):
            m.mlp_rpe.requires_grad_(not frozen)
            m.zero_grad(set_to_none=True)
        for m in (attn, plain):
            m(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc)).sum().backward()
        assert_same_grads(attn, plain, f"frozen={frozen} (seed {seed})")
        assert (attn.mlp_rpe.weight.grad is None) == frozen
    assert len(attn.cuda_graphs) == 2 and attn.cuda_graphs.counts["replays"] == 2


def test_training_dropout_draws_in_every_replay(cpu_graphs):
    """Attention dropout inside the graphs: each call draws its own mask, the backward uses it.
    (On the CPU a replay re-runs the call: seeding torch before each pair makes both modules
    draw the same masks.)"""
    seed = fresh_seed()
    attn, plain = training_modules(seed, dropout=0.3)
    sc = scene(seed, B=2, M=6, N=9)
    outs = []
    for i in range(5):
        torch.manual_seed(seed + i)
        (q1, kv1) = leaf_inputs(sc)
        out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        torch.manual_seed(seed + i)
        (q2, kv2) = leaf_inputs(sc)
        want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        out.square().sum().backward()
        want.square().sum().backward()
        if i >= 2:  # the capturing call (i = 1) drew in its warm-up runs first
            assert torch.equal(out, want), f"call {i} (seed {seed})"
            assert rel_err(q1.grad, q2.grad) <= 1e-12 and rel_err(kv1.grad, kv2.grad) <= 1e-12, f"call {i}"
        outs.append(out.detach())
    assert not torch.equal(outs[2], outs[3])  # new masks per call
    assert attn.cuda_graphs.counts["replays"] == 3


@pytest.mark.skipif(os.environ.get("TRITON_INTERPRET") != "1",
                    reason="the Triton kernels on CPU tensors need TRITON_INTERPRET=1 from the start")
def test_triton_training_calls_replay_through_the_interpreter(cpu_graphs):
    seed = fresh_seed()
    attn, plain = modules(seed, backend="triton", dtype=torch.float32, d_model=32, cuda_graphs=True)
    attn.train(), plain.train()
    for i in range(3):
        sc = scene(seed + i, d_model=32, B=1, M=5, N=9, dtype=torch.float32)
        (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
        out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], K, **kwargs_of(sc))
        out.square().sum().backward()
        want.square().sum().backward()
        assert rel_err(out, want) <= 1e-5 and rel_err(q1.grad, q2.grad) <= 1e-5 and rel_err(kv1.grad, kv2.grad) <= 1e-5
        assert_same_grads(attn, plain, f"call {i} (seed {seed})", tol=1e-5)
    assert attn.cuda_graphs.counts["replays"] == 1


# ----------------------------------------------------------------------------------------------
# CUDA: real graphs
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16-autocast"])
def test_gpu_graphs_replay_the_eager_result(dtype):
    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, plain = modules(seed, backend="auto", dtype=torch.float32, d_model=32, cuda_graphs=True)
    attn, plain = attn.to(dev), plain.to(dev)
    ctx = (torch.autocast("cuda", dtype=dtype) if dtype != torch.float32 else torch.autocast("cuda", enabled=False))
    tol = 1e-5 if dtype == torch.float32 else 1e-2
    results = []
    for i in range(4):
        sc = {k: (v.to(dev, torch.float32) if v.is_floating_point() else v.to(dev)) if torch.is_tensor(v) else v
              for k, v in scene(seed + i, d_model=32, B=2, M=37, N=300, dtype=torch.float32).items()}
        with torch.no_grad(), ctx:
            out = attn(*args_of(sc), 19, **kwargs_of(sc))
            want = plain(*args_of(sc), 19, **kwargs_of(sc))
        results.append((out, want))
        assert torch.isfinite(out).all() and rel_err(out.float(), want.float()) <= tol, f"call {i} (seed {seed})"
    assert attn.cuda_graphs.counts["replays"] == 2 and attn.cuda_graphs.counts["captures"] == 1
    for i, (out, want) in enumerate(results):  # copies: later replays left them alone
        assert rel_err(out.float(), want.float()) <= tol, f"call {i} after later replays (seed {seed})"
    with torch.no_grad(), ctx:  # an in-place weight update is read by the replay (pins refreshed)
        for m in (attn, plain):
            m.out_proj_weight.mul_(0.5)
        out, want = attn(*args_of(sc), 19, **kwargs_of(sc)), plain(*args_of(sc), 19, **kwargs_of(sc))
    assert rel_err(out.float(), want.float()) <= tol and attn.cuda_graphs.counts["replays"] == 3


def _cuda_scene(seed, B=2, M=37, N=300):
    dev = torch.device("cuda")
    sc = scene(seed, d_model=32, B=B, M=M, N=N, dtype=torch.float32)
    return {k: (v.to(dev, torch.float32) if v.is_floating_point() else v.to(dev)) if torch.is_tensor(v) else v
            for k, v in sc.items()}


@cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16-autocast"])
def test_gpu_training_graphs_give_the_eager_gradients(dtype):
    """Real forward and backward graphs: outputs, input gradients and accumulated parameter
    gradients equal the eager module's, call after call, with new inputs each call."""
    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, plain = training_modules(seed, backend="auto", dtype=torch.float32, d_model=32)
    attn, plain = attn.to(dev), plain.to(dev)
    ctx = (torch.autocast("cuda", dtype=dtype) if dtype != torch.float32 else torch.autocast("cuda", enabled=False))
    tol = 1e-5 if dtype == torch.float32 else 1e-2
    held = []
    for i in range(4):
        sc = _cuda_scene(seed + i)
        (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
        with ctx:
            out = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
            want = plain(q2, kv2, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
        g = torch.randn_like(want.float())
        (out.float() * g).sum().backward()
        (want.float() * g).sum().backward()
        assert torch.isfinite(out).all() and rel_err(out.float(), want.float()) <= tol, f"call {i} (seed {seed})"
        assert rel_err(q1.grad, q2.grad) <= tol and rel_err(kv1.grad, kv2.grad) <= tol, f"call {i} (seed {seed})"
        assert_same_grads(attn, plain, f"call {i} (seed {seed})", tol=tol)
        # the previous call's outputs stay alive during the capture (they failed it in session 44)
        held.append((out, want))
    assert attn.cuda_graphs.counts == {"eager": 1, "captures": 1, "replays": 2, "busy": 0, "evictions": 0}


@cuda
def test_gpu_training_busy_graphs_run_eagerly_and_a_retained_backward_works():
    """Two forwards before their backwards: the second runs eagerly (the graph's saved tensors
    belong to the first). A retained graph's second backward, with no replay in between,
    gives the same gradients again."""
    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, plain = training_modules(seed, backend="auto", dtype=torch.float32, d_model=32)
    attn, plain = attn.to(dev), plain.to(dev)
    sc = _cuda_scene(seed)
    for _ in range(2):
        attn(*leaf_inputs(sc), sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc)).sum().backward()
    (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
    first = attn(q1, kv1, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
    second = attn(q2, kv2, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
    assert attn.cuda_graphs.counts["busy"] == 1
    assert rel_err(first, second) <= 1e-5
    first.square().sum().backward(retain_graph=True)
    once = (q1.grad.clone(), kv1.grad.clone())
    q1.grad = kv1.grad = None
    first.square().sum().backward()
    # the same graph again, not bitwise: the kv gradients are summed with atomics
    assert rel_err(q1.grad, once[0]) <= 1e-6 and rel_err(kv1.grad, once[1]) <= 1e-6
    second.square().sum().backward()
    assert rel_err(q2.grad, once[0]) <= 1e-5 and rel_err(kv2.grad, once[1]) <= 1e-5


@cuda
def test_gpu_captures_survive_a_thread_pinning_memory():
    """A DataLoader with pin_memory=True keeps a thread that allocates pinned host memory while
    the training loop runs, so also while the module captures its graphs: the captures (inference
    and training) succeed, their replays equal the plain module, and the thread sees no error."""
    import threading

    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, plain = training_modules(seed, backend="auto", dtype=torch.float32, d_model=32)
    attn, plain = attn.to(dev), plain.to(dev)
    stop, errors, pinned = threading.Event(), [], []

    def pin_batches():  # all kept: every block is a new cudaHostAlloc, not one from the host cache
        try:
            while not stop.is_set() and len(pinned) < 50_000:  # at most ~200 MiB pinned
                pinned.append(torch.empty(4096, dtype=torch.uint8).pin_memory())
        except Exception as exc:  # noqa: BLE001 - reported by the test below
            errors.append(exc)

    thread = threading.Thread(target=pin_batches, daemon=True)
    thread.start()
    try:
        for i in range(4):
            sc = _cuda_scene(seed + i)
            with torch.no_grad():
                out = attn.eval()(*args_of(sc), 19, **kwargs_of(sc))
                want = plain.eval()(*args_of(sc), 19, **kwargs_of(sc))
            assert rel_err(out, want) <= 1e-5, f"inference call {i} (seed {seed})"
            (q1, kv1), (q2, kv2) = leaf_inputs(sc), leaf_inputs(sc)
            out = attn.train()(q1, kv1, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
            want = plain.train()(q2, kv2, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
            out.square().sum().backward()
            want.square().sum().backward()
            assert rel_err(out, want) <= 1e-5 and rel_err(kv1.grad, kv2.grad) <= 1e-5, f"training call {i}"
    finally:
        stop.set()
        thread.join(timeout=30)
    assert not errors, f"the pinning thread failed: {errors[0]!r}"
    pinned.clear()
    assert attn.cuda_graphs.counts["captures"] == 2 and attn.cuda_graphs.counts["replays"] == 4


@cuda
def test_gpu_training_loop_with_grad_scaler_and_an_optimizer():
    """The loop a user writes: fp16 autocast, GradScaler, an optimizer (in-place updates the
    replays read), the losses kept for logging; after each step the parameters equal the plain
    module's, trained the same way (SGD with momentum: linear in the gradients, whose fp16
    rounding differs between the graphs' split launch plans and eager calls)."""
    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, plain = training_modules(seed, backend="auto", dtype=torch.float32, d_model=32)
    attn, plain = attn.to(dev), plain.to(dev)
    opts = [torch.optim.SGD(m.parameters(), lr=0.1, momentum=0.9) for m in (attn, plain)]
    scalers = [torch.amp.GradScaler("cuda", init_scale=2.0**10) for _ in range(2)]  # no overflow, no skipped step
    losses = []
    for i in range(5):
        sc = _cuda_scene(seed + i)
        for m, opt, scaler in zip((attn, plain), opts, scalers):
            q, kv = leaf_inputs(sc)
            with torch.autocast("cuda", dtype=torch.float16):
                loss = m(q, kv, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc)).float().square().mean()
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            opt.zero_grad(set_to_none=True)
            losses.append(loss)
        for (name, p), p2 in zip(attn.named_parameters(), plain.parameters()):
            assert torch.isfinite(p).all() and rel_err(p, p2) <= 1e-2, f"{name} after step {i} (seed {seed})"
    assert attn.cuda_graphs.counts["replays"] == 3 and attn.cuda_graphs.counts["busy"] == 0


@cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16-autocast"])
def test_gpu_replayed_calls_never_wait_for_the_gpu(dtype):
    """A replayed call, inference or forward + backward, makes no host-device synchronisation
    (torch's sync debug mode raises on one): the host may run ahead of the GPU, which is what
    makes a replay cheaper than its eager call."""
    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, _ = training_modules(seed, backend="auto", dtype=torch.float32, d_model=32)
    attn = attn.to(dev)
    ctx = (torch.autocast("cuda", dtype=dtype) if dtype != torch.float32 else torch.autocast("cuda", enabled=False))
    sc = _cuda_scene(seed)
    for _ in range(3):  # eager, capture, replay
        with torch.no_grad(), ctx:
            attn.eval()(*args_of(sc), 19, **kwargs_of(sc))
        q, kv = leaf_inputs(sc)
        with ctx:
            out = attn.train()(q, kv, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
        torch.autograd.grad(out.float().sum(), [q, kv, *attn.parameters()])
    torch.cuda.synchronize()
    previous = torch.cuda.get_sync_debug_mode()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.no_grad(), ctx:
            attn.eval()(*args_of(sc), 19, **kwargs_of(sc))
        with ctx:
            out = attn.train()(q, kv, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
        torch.autograd.grad(out.float().sum(), [q, kv, *attn.parameters()])
    finally:
        torch.cuda.set_sync_debug_mode(previous)
    assert attn.cuda_graphs.counts["replays"] == 4 and attn.cuda_graphs.counts["busy"] == 0


@cuda
def test_gpu_training_dropout_draws_new_masks_in_each_replay():
    seed = fresh_seed()
    dev = torch.device("cuda")
    attn, _ = training_modules(seed, backend="auto", dtype=torch.float32, d_model=32, dropout=0.3)
    attn = attn.to(dev)
    sc = _cuda_scene(seed)
    outs = []
    for _ in range(5):
        q, kv = leaf_inputs(sc)
        out = attn(q, kv, sc["q_pose"], sc["kv_pose"], 19, **kwargs_of(sc))
        out.square().sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(q.grad).all() and torch.isfinite(kv.grad).all()
        outs.append(out.detach())
    assert attn.cuda_graphs.counts["replays"] == 3
    assert not torch.equal(outs[2], outs[3]) and not torch.equal(outs[3], outs[4])
