"""The ``eval`` section's old place: it lives in :mod:`h2g_points.config.eval`."""

from h2g_points.config.eval import EvalConfig

__all__ = ["EvalConfig"]
