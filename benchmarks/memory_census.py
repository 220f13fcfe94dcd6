"""What one HPTR training forward keeps for its backward, by submodule (any device, CPU included).

Counts the distinct storages autograd packs (``torch.autograd.graph.saved_tensors_hooks``) while
the model runs forward in train mode on a bench_hptr scene, parameters excluded (their autocast
copies are counted: they are kept too). A census, not a peak: the peak of a step also holds the
gradients (58 MiB fp32 for the WOMD model), autocast's weight cache and transients, and only the
GPU runs of bench_hptr measure it. What it is for: seeing, on a CPU, which layer keeps what, and
what a change to the layers saves before a GPU run confirms it.

    python -m benchmarks.memory_census                       # 64 agents, 1024 polylines, bf16, reference
    python -m benchmarks.memory_census --agents 256 --dtype fp32 --backend reference

The reference backend's KNARPE layers keep their gathered [B, M, K, D] tensors (most of its
total); the triton backend keeps per-query states only, but off CUDA it runs through the Triton
interpreter (slow at these sizes): the rows other than "knarpe attention" are the same for both.
"""

from __future__ import annotations

import argparse
import collections
from typing import Dict, List

import torch

import hptr
import knarpe_kernels as kk
from benchmarks.bench_hptr import make_scene


def census(model: torch.nn.Module, inputs: Dict[str, torch.Tensor], dtype: torch.dtype = None,
           depth: int = 1) -> Dict[str, int]:
    """{submodule (names up to ``depth`` dots; every KnarpeAttention as "knarpe attention"): bytes}."""
    where: List[str] = ["(model)"]
    handles = []

    def enter(label):
        def hook(module, args):
            where.append(label)
        return hook

    def leave(module, args, out):
        where.pop()  # (returns None: the output stays)

    for name, module in model.named_modules():
        label = None
        if isinstance(module, kk.KnarpeAttention):
            label = "knarpe attention"
        elif name and name.count(".") < depth + 1 and not isinstance(module, torch.nn.ModuleList):
            label = name
        if label:
            handles.append(module.register_forward_pre_hook(enter(label)))
            handles.append(module.register_forward_hook(leave))
    seen = set()
    by: Dict[str, int] = collections.Counter()

    def pack(t):
        storage = t.untyped_storage()
        key = (storage.data_ptr(), storage.nbytes())
        if key not in seen and not (t.requires_grad and t.is_leaf):
            seen.add(key)
            by[where[-1]] += storage.nbytes()
        return t

    device = next(model.parameters()).device.type
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), \
                torch.autocast(device, dtype=dtype or torch.bfloat16, enabled=dtype is not None):
            model(**inputs)
    finally:
        for h in handles:
            h.remove()
    return dict(by)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=64)
    p.add_argument("--map", type=int, default=1024, help="map polylines")
    p.add_argument("--dtype", choices=("bf16", "fp32"), default="bf16", help="bf16 = autocast around the fp32 model")
    p.add_argument("--backend", default="reference", choices=("reference", "triton"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--depth", type=int, default=1, help="submodule name depth of the rows")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    device = torch.device(args.device)
    model = hptr.HPTR(backend=args.backend).to(device).train()
    inputs = {k: v.to(device) for k, v in make_scene(args.agents, args.map).items()}
    by = census(model, inputs, torch.bfloat16 if args.dtype == "bf16" else None, args.depth)
    total = sum(by.values())
    print(f"HPTR training forward, {args.agents} agents, {args.map} polylines, {args.dtype}, backend "
          f"{args.backend}, {device}: {total / 2 ** 20:.1f} MiB kept for the backward "
          f"({(total - by.get('knarpe attention', 0)) / 2 ** 20:.1f} outside the KNARPE layers)")
    for name, n in sorted(by.items(), key=lambda kv: -kv[1]):
        print(f"  {name:28s} {n / 2 ** 20:8.1f} MiB")


if __name__ == "__main__":
    main()
