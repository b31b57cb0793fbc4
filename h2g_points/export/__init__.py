"""h2g_points.export: per-splat features -> a tree of groups (:mod:`~h2g_points.export.hierarchy`)
-> labelled point clouds at every level (:func:`export_work`, ``h2g-points export``), per-view label
renders (:func:`render_levels`), questions to an export (:func:`load_export`, :func:`pixel_query`)
and the viewer (:mod:`~h2g_points.export.viewer`). Names are imported on first use
(:mod:`h2g_points.utils.lazy`), as in every stage package.

    export_work("work/tumbler", "out/tumbler", load_config())
    ex = load_export("out/tumbler")   # ex.groups_of_splat(12), ex.members_by_feature(z, 0.5)
"""

from h2g_points.utils.lazy import lazy_exports

_EXPORTS = {
    "export_work": "h2g_points.export.pipeline",
    "GroupTree": "h2g_points.export.hierarchy",
    "build_hierarchy": "h2g_points.export.hierarchy",
    "read_points_ply": "h2g_points.export.ply",
    "write_points_ply": "h2g_points.export.ply",
    "load_export": "h2g_points.export.query",
    "pixel_query": "h2g_points.export.query",
    "render_levels": "h2g_points.export.renders",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
