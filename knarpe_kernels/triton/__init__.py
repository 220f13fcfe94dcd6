"""Triton kernels of knarpe.

Submodules are imported on demand (``from knarpe_kernels.triton.knn import
knn_select_triton``); importing this package does not import triton and does
not query CUDA.
"""
