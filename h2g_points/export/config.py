"""The ``export`` section's old place: it lives in :mod:`h2g_points.config.export`."""

from h2g_points.config.export import (
    DEFAULT_LEVEL_NAMES,
    EPS_COARSE,
    EPS_SCHEDULE,
    ExportConfig,
    level_names_for,
)

__all__ = ["DEFAULT_LEVEL_NAMES", "EPS_COARSE", "EPS_SCHEDULE", "ExportConfig", "level_names_for"]
