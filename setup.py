"""Builds the optional CPU pair kernel (``jaxdem/engine/pair_kernel.cc``, see
``jaxdem/engine/pair_kernel.py``); everything else is in ``pyproject.toml``.

The kernel is compiled against the XLA FFI headers that jaxlib ships. It is
optional: without a C++ compiler (or headers) ``pip install .`` still succeeds
and jaxdem uses its JAX contact law everywhere.

Flags: the float-pair arithmetic of the law is exact only without contraction
into fused multiply-adds and without reassociation (``-ffp-contract=off``, no
``-ffast-math``); ``-fno-math-errno`` and ``-fno-trapping-math`` change no
result and let the law vectorise. ``-march=native`` is used where the
compiler accepts it: the kernel is built on the machine that runs it.
"""

import os
import subprocess
import sys
import tempfile

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

FLAGS = ["-O3", "-std=c++17", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]


def _xla_ffi_include():
    try:
        import jaxlib
    except ImportError:
        return None
    path = os.path.join(os.path.dirname(jaxlib.__file__), "include")
    return path if os.path.exists(os.path.join(path, "xla", "ffi", "api", "ffi.h")) else None


class BuildKernel(build_ext):
    """``build_ext`` that finds jaxlib's headers and skips the kernel when it cannot build."""

    def build_extension(self, ext):
        include = _xla_ffi_include()
        if include is None:
            print(
                "jaxdem: jaxlib's XLA FFI headers not found; the CPU pair kernel is not built "
                "(the JAX contact law is used)",
                file=sys.stderr,
            )
            return
        ext.include_dirs.append(include)
        ext.extra_compile_args = FLAGS + (
            ["-march=native"] if self._accepts("-march=native") else []
        )
        try:
            super().build_extension(ext)
        except Exception as err:  # no compiler, or it failed: install without the kernel
            print(
                f"jaxdem: the CPU pair kernel was not built ({err}); the JAX contact law is used",
                file=sys.stderr,
            )

    def _accepts(self, flag):
        compiler = (self.compiler.compiler_so or ["c++"])[0] if self.compiler else "c++"
        with tempfile.TemporaryDirectory() as tmp:
            src = os.path.join(tmp, "probe.cc")
            with open(src, "w") as f:
                f.write("int main() { return 0; }\n")
            try:
                out = subprocess.run(
                    [compiler, flag, "-c", src, "-o", os.path.join(tmp, "p.o")], capture_output=True
                )
            except OSError:
                return False
            return out.returncode == 0


setup(
    ext_modules=[
        Extension(
            "jaxdem.engine._pair_kernel",
            sources=["jaxdem/engine/pair_kernel.cc"],
            language="c++",
            optional=True,
        )
    ],
    cmdclass={"build_ext": BuildKernel},
)
