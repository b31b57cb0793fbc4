"""h2g_points.eval: the paper's evaluation protocols (appendix B) and their inputs.

Pure protocol functions (numpy) first, then the I/O; names are imported on first use
(:mod:`h2g_points.utils.lazy`), as in every stage package:

- :mod:`~h2g_points.eval.completeness`: 3D Completeness (view-wise, level-wise, CTR).
- :mod:`~h2g_points.eval.recall`: group-recall candidates (recursive HDBSCAN), native and budgeted
  recall, budget-curve AUC.
- :mod:`~h2g_points.eval.points`: 3D point metrics of an export on a synthetic scene.
- :mod:`~h2g_points.eval.garfield`: GARField's annotation layout (reader and writer, COCO masks,
  nerfstudio cameras).
- :mod:`~h2g_points.eval.synthetic`: the synthetic scenes' ground truth and their query sets.
- :mod:`~h2g_points.eval.pipeline`: ``evaluate(out, gt, cfg)`` (``h2g-points eval OUT --gt GT``).
"""

from h2g_points.utils.lazy import lazy_exports

_EXPORTS = {
    "EvalConfig": "h2g_points.config.eval",
    "CompletenessResult": "h2g_points.eval.completeness",
    "affinity_map": "h2g_points.eval.completeness",
    "iou_curve": "h2g_points.eval.completeness",
    "mean_completeness": "h2g_points.eval.completeness",
    "threshold_grid": "h2g_points.eval.completeness",
    "EvalCamera": "h2g_points.eval.garfield",
    "QuerySet": "h2g_points.eval.garfield",
    "read_query_set": "h2g_points.eval.garfield",
    "read_query_sets": "h2g_points.eval.garfield",
    "read_transform": "h2g_points.eval.garfield",
    "rle_decode": "h2g_points.utils.rle",
    "rle_encode": "h2g_points.utils.rle",
    "write_query_set": "h2g_points.eval.garfield",
    "evaluate": "h2g_points.eval.pipeline",
    "point_metrics": "h2g_points.eval.points",
    "read_point_labels": "h2g_points.eval.points",
    "read_points_levels": "h2g_points.eval.points",
    "RecallResult": "h2g_points.eval.recall",
    "budget_auc": "h2g_points.eval.recall",
    "group_recall": "h2g_points.eval.recall",
    "iou_matrix": "h2g_points.eval.recall",
    "pool_recall": "h2g_points.eval.recall",
    "recursive_hdbscan": "h2g_points.eval.recall",
    "view_candidates": "h2g_points.eval.recall",
    "write_garfield_annotations": "h2g_points.eval.synthetic",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
