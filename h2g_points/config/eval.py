"""Settings of the evaluation protocols (section ``eval``; paper appendix B)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from h2g_points.config.export import EPS_SCHEDULE
from h2g_points.config.fields import check_choices
from h2g_points.errors import InputError


@dataclass
class EvalConfig:
    thresholds: int = 1000
    """3D Completeness: thresholds swept linearly in [0, max_threshold]."""
    max_threshold: float = 0.99
    budgets: list[int] = field(default_factory=lambda: [50, 100, 150, 180, 300, 500, 750, 1000, 1500, 2000])
    budget_seeds: int = 100
    """Group recall: random candidate draws per budget (seeds base_seed .. base_seed + budget_seeds - 1)."""
    base_seed: int = 0
    auc_budgets: list[int] = field(default_factory=lambda: [500, 2000])
    """Normalised budget-curve AUCs reported (each must be one of the budgets)."""
    min_size: int = 30
    """Group recall: HDBSCAN min_samples / min_cluster_size and the smallest kept candidate."""
    max_candidates: int = 10000
    eps_schedule: list[float] = field(default_factory=lambda: list(EPS_SCHEDULE))
    """Group recall: the paper's coarse-to-fine cluster-selection epsilons."""
    max_cluster_points: int = 3000
    """Group recall: HDBSCAN sees at most this many pixels of a leaf (a seeded random subset); the
    other pixels join the nearest cluster centroid (not in the paper; for CPU speed)."""
    feature_span: bool = True
    """Group recall: HDBSCAN clusters the pixels' features in the coordinates of their own span
    (:func:`h2g_points.eval.recall.span_coordinates`: every distance kept, 33 of 256 dimensions for
    the default field), not in the rendered D dimensions; the candidates then differ from ``false``
    only where rounding breaks HDBSCAN's ties another way (docs/METHOD.md section 5). The default
    renderer then draws the maps in those coordinates directly (``render_tangent(compact=True)``),
    which 3D Completeness reads too (the same distances to float32 rounding)."""
    min_gt_pixels: int = 30
    """Ground-truth groups with fewer pixels in a view are left out of that view's group recall."""
    views: Literal["held-out", "all"] = "held-out"
    """Synthetic ground truth: the views evaluated, 'held-out' (all views if none is held out) or 'all'."""
    queries: int = 5
    """Synthetic ground truth: 3D Completeness query sets (one 3D point each) drawn from the GT points."""
    query_views: int = 3
    """Views per query set (GARField's benchmark uses 3)."""
    max_recall_views: int = 0
    """Group recall on at most this many of the evaluated views (0: all)."""
    point_match_distance: float = 0.0
    """3D point metrics: splat-to-GT-point match distance in scene units (0: 3x the median GT spacing)."""

    def validate(self) -> None:
        check_choices(self, "eval")
        if self.thresholds < 1:
            raise InputError(f"config key 'eval.thresholds': expected >= 1, got {self.thresholds}")
        if not 0.0 < self.max_threshold <= 1.0:
            raise InputError(f"config key 'eval.max_threshold': expected in (0, 1], got {self.max_threshold}")
        if not self.budgets or any(k < 1 for k in self.budgets):
            raise InputError(f"config key 'eval.budgets': expected positive integers, got {self.budgets}")
        if self.budget_seeds < 1:
            raise InputError(f"config key 'eval.budget_seeds': expected >= 1, got {self.budget_seeds}")
        bad = [k for k in self.auc_budgets if k not in self.budgets]
        if bad:
            raise InputError(f"config key 'eval.auc_budgets': {bad} not among eval.budgets {self.budgets}")
        if self.min_size < 2:
            raise InputError(f"config key 'eval.min_size': expected >= 2, got {self.min_size}")
        if self.max_candidates < 1:
            raise InputError(f"config key 'eval.max_candidates': expected >= 1, got {self.max_candidates}")
        if not self.eps_schedule or any(e <= 0 for e in self.eps_schedule):
            raise InputError("config key 'eval.eps_schedule': expected a non-empty list of epsilons > 0")
        if self.max_cluster_points < 2 * self.min_size:
            raise InputError(
                f"config key 'eval.max_cluster_points': expected >= 2 * eval.min_size = {2 * self.min_size}, "
                f"got {self.max_cluster_points}"
            )
        if self.queries < 0 or self.query_views < 1:
            raise InputError(
                f"config keys 'eval.queries' / 'eval.query_views': expected >= 0 / >= 1, got {self.queries} / {self.query_views}"
            )
        if self.max_recall_views < 0 or self.point_match_distance < 0:
            raise InputError(
                "config keys 'eval.max_recall_views' and 'eval.point_match_distance': expected >= 0"
            )
