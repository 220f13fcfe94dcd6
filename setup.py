"""Build script. The native extension (csrc/) is optional and not built yet; see csrc/README.md.

``pip install .`` needs only torch: no compiler, no CUDA.
"""

from setuptools import setup

setup()
