"""Benchmarks of knarpe_kernels: shapes and scenes (cases), forward / backward / KNN timings,
the one-call GPU check (gpu_check) and the plots and tables (plot).

    python benchmarks/gpu_check.py --out OUT [--quick] [--only check,forward,knn,backward]
    python benchmarks/gpu_check.py --device cpu --quick --out /tmp/smoke     # smoke test, no GPU
    python -m benchmarks.plot --results OUT                                  # docs/benchmarks.md + PNGs
    pytest benchmarks/ --benchmark-only                                      # pytest-benchmark cases
"""
