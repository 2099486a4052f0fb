"""The package list and advtok's optional C library of hot loops (advtok/_native.c).

Everything else is in pyproject.toml. The packages are found, not listed, so that a new
subpackage cannot be forgotten; ``cli/`` ships as ``advtok.cli``, never as a top-level ``cli``.

The library is loaded with ctypes, not imported. Without a C compiler the build skips it and advtok
runs its reference backend (advtok/_reference.py: numpy and HF tokenizers), with the same ids.
"""

import os

from setuptools import Extension, find_packages, setup
from setuptools.command.build_ext import build_ext


class BuildExt(build_ext):
    def build_extensions(self):
        if self.compiler.compiler_type != "msvc":  # -std=c99 also keeps GCC from fusing multiply-adds
            for ext in self.extensions:
                ext.extra_compile_args = ["-O3", "-std=c99"]
        super().build_extensions()

    def get_export_symbols(self, ext):
        return []  # a ctypes library, not a Python module: there is no PyInit_ to export


native = Extension("advtok._native_lib", ["advtok/_native.c"], optional=True,
                   libraries=[] if os.name == "nt" else ["m"])
packages = find_packages(include=["advtok", "advtok.*"])
packages += ["advtok." + name for name in find_packages(include=["cli", "cli.*"])]
setup(packages=packages, package_dir={"advtok.cli": "cli"}, ext_modules=[native], cmdclass={"build_ext": BuildExt})
