"""The ``scene`` section's old place: it lives in :mod:`h2g_points.config.scene`."""

from h2g_points.config.scene import SceneConfig

__all__ = ["SceneConfig"]
