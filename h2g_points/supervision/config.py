"""The ``supervision`` section's old place: it lives in :mod:`h2g_points.config.supervision`."""

from h2g_points.config.supervision import (
    DESCRIPTOR_SOURCES,
    PROPOSAL_SOURCES,
    TREE_MODES,
    SupervisionConfig,
)

__all__ = ["DESCRIPTOR_SOURCES", "PROPOSAL_SOURCES", "TREE_MODES", "SupervisionConfig"]
