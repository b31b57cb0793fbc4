"""The group colours' old place: they live in :mod:`h2g_points.utils.palette`."""

from h2g_points.utils.palette import UNASSIGNED_RGB, group_colors

__all__ = ["UNASSIGNED_RGB", "group_colors"]
