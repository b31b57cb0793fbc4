"""3D Completeness (paper appendix B.1): query-conditioned masks from one tangent affinity map per view.

For a query pixel q of a view, the score of pixel p is ``exp(-|z(p) - z(q)|^2)`` where ``z`` is the
rendered tangent feature (``log0`` of the Lorentz feature). The candidate mask at threshold t is
``score >= t``; thresholds are swept linearly in [0, 0.99] (1000 of them).

- view-wise: for every (view, level) the best threshold; the level's score is the mean over views.
- level-wise: one threshold per level, the one maximising the summed IoU over the views; every view
  of the level is scored at that shared threshold.
- CTR (Cross-view Threshold Retention): level-wise over view-wise, per level; its mean is the mean
  of the per-level ratios (this reproduces the paper's Table 2 "Mean" column from its per-level
  columns, e.g. GARField*: (0.998 + 0.967 + 0.959) / 3 = 0.975).
- The per-level means average the levels that have ground truth ("ignoring unavailable levels").

The sweep is vectorised: scores are sorted once per map; for every threshold the predicted-positive
count comes from ``searchsorted`` and the true-positive count from a cumulative sum of the sorted
ground truth, so the 1000 thresholds cost one sort plus O(T log P).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from h2g_points.errors import InputError


def threshold_grid(count: int = 1000, max_threshold: float = 0.99) -> np.ndarray:
    """The paper's thresholds: ``count`` values linearly spaced in [0, max_threshold] (float64 [T])."""
    if count < 1:
        raise InputError(f"config key 'eval.thresholds': expected >= 1, got {count}")
    if not 0.0 < max_threshold <= 1.0:
        raise InputError(f"config key 'eval.max_threshold': expected in (0, 1], got {max_threshold}")
    return np.linspace(0.0, max_threshold, count)


def query_pixel(xy: Sequence[float], width: int, height: int) -> tuple[int, int]:
    """(row, col) of the pixel that contains the point ``xy = [x, y]`` (pixel centres at +0.5)."""
    x, y = float(xy[0]), float(xy[1])
    col, row = int(np.floor(x)), int(np.floor(y))
    if not (0 <= col < width and 0 <= row < height):
        raise InputError(f"query click_position [{x}, {y}]: expected inside the {width}x{height} image")
    return row, col


def affinity_map(tangent: np.ndarray, query_xy: Sequence[float]) -> np.ndarray:
    """``exp(-|z(p) - z(q)|^2)`` for every pixel p of a rendered tangent map.

    tangent: [H, W, D] rendered tangent features; query_xy: [x, y] in pixels. Returns float64 [H, W].
    """
    z = np.asarray(tangent)
    if z.ndim != 3:
        raise InputError(f"tangent map: expected [H, W, D], got shape {list(z.shape)}")
    h, w, _ = z.shape
    row, col = query_pixel(query_xy, w, h)
    zq = z[row, col].astype(np.float64)
    out = np.empty((h, w), dtype=np.float64)
    step = max(1, (1 << 22) // max(1, w * z.shape[2]))  # rows per chunk: ~32 MB of float64 at a time
    for r in range(0, h, step):
        diff = z[r : r + step].astype(np.float64) - zq
        out[r : r + step] = np.exp(-np.einsum("hwd,hwd->hw", diff, diff))
    return out


def iou_curve(scores: np.ndarray, gt: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """IoU of ``scores >= t`` with the boolean mask ``gt`` for every threshold t (float64 [T]).

    An empty union (no predicted and no ground-truth pixel) gives IoU 0.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    g = np.asarray(gt, dtype=bool).ravel()
    if s.shape != g.shape:
        raise InputError(
            f"score map and ground-truth mask: expected the same shape, got {np.shape(scores)} and {np.shape(gt)}"
        )
    t = np.asarray(thresholds, dtype=np.float64)
    order = np.argsort(s, kind="stable")
    s_sorted = s[order]
    g_sorted = g[order]
    # gt pixels among the first i sorted (lowest) scores, i = 0..P
    gt_below = np.concatenate([[0], np.cumsum(g_sorted, dtype=np.int64)])
    first = np.searchsorted(s_sorted, t, side="left")  # index of the first score >= t
    n_pred = s.size - first
    n_gt = int(gt_below[-1])
    tp = n_gt - gt_below[first]
    union = n_pred + n_gt - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / np.maximum(union, 1), 0.0)
    return iou.astype(np.float64)


@dataclass
class LevelCompleteness:
    """One level of one query set."""

    name: str
    views: list[int]
    """Indices of the views that have ground truth at this level."""
    view_wise: list[float]
    """Best IoU per view (over its own best threshold)."""
    view_thresholds: list[float]
    level_wise: list[float]
    """IoU per view at the level's shared threshold."""
    level_threshold: float

    @property
    def view_wise_mean(self) -> float:
        return float(np.mean(self.view_wise))

    @property
    def level_wise_mean(self) -> float:
        return float(np.mean(self.level_wise))

    @property
    def ctr(self) -> float:
        v = self.view_wise_mean
        return float(self.level_wise_mean / v) if v > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "views": self.views,
            "view_wise": self.view_wise,
            "view_thresholds": self.view_thresholds,
            "level_wise": self.level_wise,
            "level_threshold": self.level_threshold,
            "view_wise_mean": self.view_wise_mean,
            "level_wise_mean": self.level_wise_mean,
            "ctr": self.ctr,
        }


@dataclass
class CompletenessResult:
    levels: dict[str, LevelCompleteness] = field(default_factory=dict)

    @property
    def view_wise_mean(self) -> float:
        return float(np.mean([lv.view_wise_mean for lv in self.levels.values()])) if self.levels else 0.0

    @property
    def level_wise_mean(self) -> float:
        return float(np.mean([lv.level_wise_mean for lv in self.levels.values()])) if self.levels else 0.0

    @property
    def ctr_mean(self) -> float:
        return float(np.mean([lv.ctr for lv in self.levels.values()])) if self.levels else 0.0

    def to_dict(self) -> dict:
        return {
            "levels": {k: v.to_dict() for k, v in self.levels.items()},
            "view_wise_mean": self.view_wise_mean,
            "level_wise_mean": self.level_wise_mean,
            "ctr_mean": self.ctr_mean,
        }


def completeness(
    score_maps: Sequence[np.ndarray],
    gt_masks: Mapping[str, Sequence[np.ndarray | None]],
    thresholds: np.ndarray,
) -> CompletenessResult:
    """3D Completeness of one query set.

    score_maps: V affinity maps [H_v, W_v] (one per evaluation view, from :func:`affinity_map`);
    gt_masks: level name -> V boolean masks [H_v, W_v] (None where a view has no mask at that level);
    thresholds: [T] (see :func:`threshold_grid`). Levels without any mask are left out.
    """
    maps = [np.asarray(m) for m in score_maps]
    t = np.asarray(thresholds, dtype=np.float64)
    out = CompletenessResult()
    for name, masks in gt_masks.items():
        if len(masks) != len(maps):
            raise InputError(
                f"ground truth of level {name!r}: expected one mask (or None) per view ({len(maps)}), got {len(masks)}"
            )
        views = [v for v, m in enumerate(masks) if m is not None]
        if not views:
            continue
        curves = np.stack([iou_curve(maps[v], masks[v], t) for v in views])  # [V', T]
        best = curves.argmax(axis=1)
        shared = int(curves.sum(axis=0).argmax())
        out.levels[str(name)] = LevelCompleteness(
            name=str(name),
            views=views,
            view_wise=[float(curves[i, best[i]]) for i in range(len(views))],
            view_thresholds=[float(t[b]) for b in best],
            level_wise=[float(c) for c in curves[:, shared]],
            level_threshold=float(t[shared]),
        )
    return out


def mean_completeness(results: Sequence[CompletenessResult]) -> dict:
    """Average several query sets of one scene: per level (over the sets that have it) and overall."""
    names: list[str] = []
    for r in results:
        for k in r.levels:
            if k not in names:
                names.append(k)
    levels = {}
    for k in names:
        got = [r.levels[k] for r in results if k in r.levels]
        v = float(np.mean([g.view_wise_mean for g in got]))
        lw = float(np.mean([g.level_wise_mean for g in got]))
        levels[k] = {
            "view_wise": v,
            "level_wise": lw,
            "ctr": float(np.mean([g.ctr for g in got])),
            "queries": len(got),
        }
    if not levels:
        return {"levels": {}, "view_wise_mean": None, "level_wise_mean": None, "ctr_mean": None, "queries": 0}
    return {
        "levels": levels,
        "view_wise_mean": float(np.mean([x["view_wise"] for x in levels.values()])),
        "level_wise_mean": float(np.mean([x["level_wise"] for x in levels.values()])),
        "ctr_mean": float(np.mean([x["ctr"] for x in levels.values()])),
        "queries": len(results),
    }
