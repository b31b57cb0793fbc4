"""Benchmark and maintenance scripts of the repository, run from its root: ``python -m tools.NAME``."""
