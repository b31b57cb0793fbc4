"""Package faces that import their names on first use (every stage package's ``__init__.py``), so
that ``import h2g_points.<stage>`` and the CLI's ``--help`` stay light.

    _EXPORTS = {"load_scene": "h2g_points.scene.colmap", ...}
    __all__ = sorted(_EXPORTS)
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
"""

from __future__ import annotations

import importlib
import sys


def lazy_exports(package: str, exports: dict[str, str]):
    """``(__getattr__, __dir__)`` of a package whose names ``exports`` (name -> defining module) are
    imported when first asked for and then kept in the package."""

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
