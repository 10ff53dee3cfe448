"""Build of the optional compiled twin of the filter's distance kernel (see filter/_curvature.c).

Everything else lives in pyproject.toml. `optional=True`: without a C compiler the package still
installs and the filter uses its numpy implementation.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("filter._curvature", ["filter/_curvature.c"], extra_compile_args=["-O2"], optional=True)])
