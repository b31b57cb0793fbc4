"""The ``colour``, ``grouping`` and ``loss`` sections' old place: they live in :mod:`h2g_points.config.train`."""

from h2g_points.config.train import ColourConfig, GroupingConfig, LossConfig

__all__ = ["ColourConfig", "GroupingConfig", "LossConfig"]
