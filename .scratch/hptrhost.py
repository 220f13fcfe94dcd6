"""Host time of an eager HPTR forward / stream step with the Triton kernels stubbed (CPU)."""
import os, sys, time
os.environ["TRITON_INTERPRET"] = "1"
sys.path.insert(0, os.getcwd())
import torch
import triton.runtime.interpreter as I
I.InterpretedFunction.run = lambda self, *a, **k: None
import hptr
from benchmarks.bench_hptr import make_scene, TINY_MODEL, MAP_KEYS, STEP_KEYS
torch.set_num_threads(1)
A, M = 8, 32
inputs = make_scene(A, M, n_tl=4, seed=0)
for backend in ("triton", "reference"):
    model = hptr.HPTR(backend=backend, **TINY_MODEL).eval()
    with torch.no_grad():
        for _ in range(3): model(**inputs)
        t = time.perf_counter(); n = 20
        for _ in range(n): model(**inputs)
        off = (time.perf_counter() - t) / n
        s = model.stream(*(inputs[k] for k in MAP_KEYS))
        args = {k: inputs[k] for k in STEP_KEYS}
        for _ in range(3): s.step(**args)
        t = time.perf_counter()
        for _ in range(n): s.step(**args)
        st = (time.perf_counter() - t) / n
    print(f"{backend}: offline {off*1e3:.2f} ms, stream step {st*1e3:.2f} ms (host, tiny model, kernels stubbed)")
if len(sys.argv) > 1:
    import cProfile, pstats
    model = hptr.HPTR(backend="triton", **TINY_MODEL).eval()
    with torch.no_grad():
        model(**inputs)
        pr = cProfile.Profile(); pr.enable()
        for _ in range(10): model(**inputs)
        pr.disable()
    pstats.Stats(pr).sort_stats("tottime").print_stats(25)
