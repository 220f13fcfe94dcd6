"""Host time of one eager KnarpeAttention call, kernels stubbed out (TRITON_INTERPRET=1, CPU)."""
import os, sys, time, cProfile, pstats
os.environ["TRITON_INTERPRET"] = "1"
sys.path.insert(0, os.getcwd())
import torch
import triton.runtime.interpreter as I
I.InterpretedFunction.run = lambda self, *a, **k: None   # no kernel work: host path only
from benchmarks import cases as C
torch.set_num_threads(1)
case = [c for c in C.CASES if c.name == sys.argv[1]][0] if len(sys.argv) > 1 else [c for c in C.CASES if c.name == "enhance-TL"][0]
case = C.tiny(case)
scene = C.make_scene(case, device="cpu", seed=0)
mod = C.make_module(case, device="cpu", seed=0, backend="triton")
args = (scene["q"], scene["kv"], scene["q_pose"], scene["kv_pose"], case.k)
kw = dict(kv_invalid=scene["kv_invalid"])
with torch.no_grad():
    for _ in range(20): mod(*args, **kw)
    n = 300
    t = time.perf_counter()
    for _ in range(n): mod(*args, **kw)
    dt = (time.perf_counter() - t) / n
    print(f"{case.name}: {dt*1e6:.1f} us per call (host, kernels stubbed; tiny shapes so aten work is small)")
    pr = cProfile.Profile(); pr.enable()
    for _ in range(100): mod(*args, **kw)
    pr.disable()
    pstats.Stats(pr).sort_stats("cumulative").print_stats(35)
