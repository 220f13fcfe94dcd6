"""knarpe_kernels: fused KNARPE attention (k-nearest-neighbour attention with relative pose
encoding, from HPTR) for PyTorch.

Importing this package never touches CUDA and never imports Triton; backends load lazily.
"""

from .dispatch import explain_backend, gc_paused, graph_mode
from .encoding import pose_encoding, relative_pose
from .functional import knarpe_attention, knn_select
from .module import KnarpeAttention

__all__ = ["KnarpeAttention", "knarpe_attention", "knn_select", "relative_pose", "pose_encoding", "explain_backend",
           "gc_paused", "graph_mode"]
__version__ = "0.1.0"
