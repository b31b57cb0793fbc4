"""h2g_points.train: the colour stage (:mod:`~h2g_points.train.colour`: splats fitted to the photos)
and the grouping stage (:mod:`~h2g_points.train.grouping`: per-splat hyperbolic features trained with
the hierarchy losses of :mod:`~h2g_points.train.losses`), driven by :func:`train`
(``h2g-points train``). Names are imported on first use (:mod:`h2g_points.utils.lazy`), as in every
stage package.

    reports = train("data/tumbler", "work/tumbler", load_config())
    field = GroupingField.load("work/tumbler")   # field.render_tangent(view, splats) -> [H, W, D]
"""

from h2g_points.utils.lazy import lazy_exports

_EXPORTS = {
    "train": "h2g_points.train.pipeline",
    "train_colour": "h2g_points.train.colour",
    "train_grouping": "h2g_points.train.grouping",
    "GroupingField": "h2g_points.train.field",
    "Forest": "h2g_points.train.losses",
    "hierarchy_loss": "h2g_points.train.losses",
    "euclidean_loss": "h2g_points.train.losses",
    "render_topk": "h2g_points.train.views",
    "core_available": "h2g_points.train._kernels",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
