"""Benchmark and maintenance scripts of the repository, run from its root: ``python -m tools.NAME``.

Importing the package first sets its OpenMP defaults (:mod:`h2g_points._openmp`) before a tool
imports torch, so that the tools measure what the package's users get."""

import h2g_points  # noqa: F401
