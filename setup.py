"""Build of the optional compiled twins of the filter's distance kernel (filter/_curvature.c), of its
spatial index query (filter/_grid.c) and of its active-set QP shortcut (filter/_active_set.c).

Everything else lives in pyproject.toml. `optional=True`: without a C compiler the package still
installs and the filter uses its numpy implementation.
"""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension(name, [source], extra_compile_args=["-O2"], optional=True)
    for name, source in (("filter._curvature", "filter/_curvature.c"), ("filter._grid", "filter/_grid.c"),
                         ("filter._active_set", "filter/_active_set.c"))
])
