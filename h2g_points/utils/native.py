"""Optional compiled modules: imported once per process, switched off by an environment variable.

core = optional_core("h2g_points.train._colour_core", "H2G_COLOUR_CORE")  # module or None
"""

from __future__ import annotations

import functools
import importlib
import os


@functools.cache
def _imported(module: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        return None


def optional_core(module: str, env: str):
    """The compiled ``module``, or None when it is not built or ``env`` is ``0`` in the environment
    (read on every call, so that a test can switch the fallback on and off)."""
    if os.environ.get(env, "1") == "0":
        return None
    return _imported(module)
