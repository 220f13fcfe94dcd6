"""Build script: the pure-Python package always, the native extension only when it can be built.

``pip install .`` needs no compiler and no CUDA. The extension ``knarpe_kernels._C`` (see
csrc/README.md) is built from csrc/*.cpp (plus csrc/*.cu when CUDA's compiler is found) only if

* there are sources in csrc/ (none yet),
* torch is importable at build time, i.e. the build is not isolated:
  ``pip install --no-build-isolation -e .`` (scripts/demo.sh and scripts/test.sh do this),
* a C++ compiler is on PATH, and KNARPE_NATIVE is not ``0``.

A failed compile does not fail the install (the extension is optional; knarpe_kernels.native
then says why it is missing) unless KNARPE_NATIVE=1, which makes it required.
"""

import glob
import os
import shutil
import sys

from setuptools import setup


def _say(msg):
    print(f"knarpe setup.py: {msg}", file=sys.stderr)


def native_extension():
    mode = os.environ.get("KNARPE_NATIVE", "auto")  # auto | 0 (never) | 1 (required)
    cpp = sorted(glob.glob(os.path.join("csrc", "*.cpp")))
    if mode == "0" or not cpp:
        return {}
    try:
        from torch.utils import cpp_extension
    except ImportError:
        _say("torch is not importable at build time (isolated build?): skipping knarpe_kernels._C; "
             "use pip install --no-build-isolation -e .")
        return {}
    if shutil.which(os.environ.get("CXX", "c++")) is None:
        _say("no C++ compiler on PATH: skipping knarpe_kernels._C")
        return {}
    cu = sorted(glob.glob(os.path.join("csrc", "*.cu")))
    use_cuda = bool(cu) and cpp_extension.CUDA_HOME is not None and os.environ.get("KNARPE_NATIVE_CUDA", "1") != "0"
    cls = cpp_extension.CUDAExtension if use_cuda else cpp_extension.CppExtension
    args = {"cxx": ["-O3", "-std=c++17"]}
    if use_cuda:
        args["nvcc"] = ["-O3", "-std=c++17", "--use_fast_math"]
    ext = cls("knarpe_kernels._C", cpp + (cu if use_cuda else []), extra_compile_args=args,
              define_macros=[("KNARPE_WITH_CUDA", "1")] if use_cuda else [])
    ext.optional = mode != "1"

    class BuildExt(cpp_extension.BuildExtension):
        def build_extension(self, ext):
            try:
                super().build_extension(ext)
            except Exception as exc:  # ninja reports failures as RuntimeError, not CompileError
                if not getattr(ext, "optional", False):
                    raise
                _say(f"building {ext.name} failed, installing without it ({exc.__class__.__name__}: {exc})")

    _say(f"building knarpe_kernels._C from {len(cpp)} C++{' and %d CUDA' % len(cu) if use_cuda else ''} source(s)")
    return {"ext_modules": [ext], "cmdclass": {"build_ext": BuildExt}}


setup(**native_extension())
