"""h2g_points.eval: the paper's evaluation protocols (appendix B) and their inputs.

Pure protocol functions (numpy) first, then the I/O:

- :mod:`~h2g_points.eval.completeness`: 3D Completeness (view-wise, level-wise, CTR).
- :mod:`~h2g_points.eval.recall`: group-recall candidates (recursive HDBSCAN), native and budgeted
  recall, budget-curve AUC.
- :mod:`~h2g_points.eval.points`: 3D point metrics of an export on a synthetic scene.
- :mod:`~h2g_points.eval.garfield`: GARField's annotation layout (reader and writer, COCO masks,
  nerfstudio cameras).
- :mod:`~h2g_points.eval.synthetic`: the synthetic scenes' ground truth and their query sets.
- :mod:`~h2g_points.eval.pipeline`: ``evaluate(out, gt, cfg)`` (``h2g-points eval OUT --gt GT``).
"""

from h2g_points.config.eval import EvalConfig
from h2g_points.eval.completeness import (
    CompletenessResult,
    affinity_map,
    completeness,
    iou_curve,
    mean_completeness,
    threshold_grid,
)
from h2g_points.eval.garfield import (
    EvalCamera,
    QuerySet,
    read_query_set,
    read_query_sets,
    read_transform,
    rle_decode,
    rle_encode,
    write_query_set,
)
from h2g_points.eval.points import point_metrics, read_point_labels, read_points_levels
from h2g_points.eval.recall import (
    RecallResult,
    budget_auc,
    group_recall,
    iou_matrix,
    pool_recall,
    recursive_hdbscan,
    view_candidates,
)

__all__ = [
    "CompletenessResult",
    "EvalCamera",
    "EvalConfig",
    "QuerySet",
    "RecallResult",
    "affinity_map",
    "budget_auc",
    "completeness",
    "evaluate",
    "group_recall",
    "iou_curve",
    "iou_matrix",
    "mean_completeness",
    "point_metrics",
    "pool_recall",
    "read_point_labels",
    "read_points_levels",
    "read_query_set",
    "read_query_sets",
    "read_transform",
    "recursive_hdbscan",
    "rle_decode",
    "rle_encode",
    "threshold_grid",
    "view_candidates",
    "write_garfield_annotations",
    "write_query_set",
]


def __getattr__(name):  # the I/O entry points import the scene and training stages lazily
    if name == "evaluate":
        from h2g_points.eval.pipeline import evaluate

        return evaluate
    if name == "write_garfield_annotations":
        from h2g_points.eval.synthetic import write_garfield_annotations

        return write_garfield_annotations
    raise AttributeError(f"module 'h2g_points.eval' has no attribute {name!r}")
