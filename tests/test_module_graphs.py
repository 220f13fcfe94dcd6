"""KnarpeAttention(cuda_graphs=...): the module's own CUDA graphs of inference calls
(knarpe_kernels.graphed).

On the CPU the CUDA runner is replaced by one that runs the captured call again at every replay
and copies its result into the static outputs (as a graph writes them), and the device rule
accepts CPU tensors: that checks the signatures, the static inputs and their aliases, the
copies handed back, the eager fallbacks and the cache's bounds. The CUDA tests at the end
capture real graphs (and run the Triton kernels in them).
"""

from __future__ import annotations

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

    def __init__(self, device, warmup):
        self.warmup, self.replays, self.warmups = warmup, 0, 0
        ReplayingRunner.instances.append(self)

    def capture(self, run, context):
        self.run, self.context = run, context
        with context():
            for _ in range(self.warmup):
                run()
                self.warmups += 1
            self.out = run()
        return self.out

    def replay(self):
        self.replays += 1
        with self.context():
            new = self.run()
        for static, fresh in zip(pytree.tree_leaves(self.out), pytree.tree_leaves(new)):
            static.copy_(fresh)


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
    plain = kk.KnarpeAttention(d_model, H, backend=backend).to(dtype)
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
    assert attn.cuda_graphs.counts == {"eager": 1, "captures": 1, "replays": 2, "evictions": 0}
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
    assert graph.copy_slots == [0, 2, 4]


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
    assert graphs.counts == {"eager": 3, "captures": 3, "replays": 1, "evictions": 1}
    kept = sorted(key[0][0][0][1] for key in graphs._graphs)  # q's shape [B, M, D]: M
    assert kept == [3, 5]
    graphs.clear()
    assert len(graphs) == 0


@pytest.mark.parametrize("why", ["grad", "training-dropout", "graph_mode", "option-off"])
def test_calls_that_stay_eager(cpu_graphs, why):
    seed = fresh_seed()
    attn, plain = modules(seed, cuda_graphs=why != "option-off", dropout=0.1 if why == "training-dropout" else 0.0)
    sc = scene(seed, B=1, M=4, N=6)
    if why == "training-dropout":
        attn.train()
    for _ in range(3):
        if why == "grad":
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
    with torch.no_grad():
        reason = attn.why_not_graphed(sc["q"])
    expect = {"grad": None, "training-dropout": "dropout", "graph_mode": None, "option-off": "cuda_graphs=False"}[why]
    assert (reason is None) if expect is None else (expect in reason)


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
    assert attn.cuda_graphs.counts == {"eager": 0, "captures": 0, "replays": 0, "evictions": 0}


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
        def capture(self, run, context):
            raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(graphed, "new_runner", Failing)
    with torch.no_grad():
        attn(*args_of(sc), K, **kwargs_of(sc))
        with pytest.raises(RuntimeError, match="cuda_graphs=False"):
            attn(*args_of(sc), K, **kwargs_of(sc))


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
