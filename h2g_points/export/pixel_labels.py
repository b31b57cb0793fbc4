"""Per-pixel group labels from a view's top-K contributors (what ``render-levels`` writes and what
a pixel query answers).

A pixel's label at level 0 is the label with the largest summed compositing weight among its top-K
contributors (``export.render_top_k``); at level k + 1 the same among the contributors inside the
group chosen at level k, so a pixel's labels are nested across levels as the splats' are. Pixels
whose rendered alpha is below ``export.render_min_alpha`` (or whose contributors are all
unassigned) get no label.

The vote runs in the compiled ``h2g_points.export._export_core`` (``csrc/vote.cpp``, one pass over the
pixels on every core) when it is built; the numpy code below is the fallback and the specification
(tests compare both; ``H2G_EXPORT_CORE=0`` forces numpy). Both sum the weights in double precision,
in contributor order in the core: they can differ only where two labels' sums agree to rounding.
"""

from __future__ import annotations

import numpy as np
import torch

from h2g_points.errors import InputError
from h2g_points.utils.native import optional_core


def _core():
    """The compiled vote (None when not built, or with ``H2G_EXPORT_CORE=0``)."""
    return optional_core("h2g_points.export._export_core", "H2G_EXPORT_CORE")


def vote_labels(
    ids: np.ndarray, weights: np.ndarray, labels: np.ndarray, chunk: int = 65536, method: str = "auto"
) -> np.ndarray:
    """Per pixel, coarse to fine: the label with the largest summed weight among the top-K contributors.

    ids int [..., K] (-1 padding), weights float [..., K], labels int [N, L] (-1 unassigned)
    -> int32 [..., L], -1 where no contributor has a label. At level k + 1 only the contributors
    inside the group chosen at level k vote, so the labels of a pixel are nested like the splats'.
    Ties go to the label of the earlier contributor. ``method``: ``"auto"`` (the compiled core when
    built), ``"numpy"``.
    """
    if method not in ("auto", "numpy"):
        raise InputError(f"vote_labels: method expected 'auto' or 'numpy', got {method!r}")
    ids = np.asarray(ids)
    weights = np.asarray(weights)
    if weights.dtype not in (np.float32, np.float64):  # the core takes these two
        weights = weights.astype(np.float64)
    labels = np.asarray(labels)
    if ids.shape != weights.shape:
        raise InputError(
            f"ids and weights must have one shape, got {list(ids.shape)} and {list(weights.shape)}"
        )
    lead, k = ids.shape[:-1], ids.shape[-1]
    core = _core() if method == "auto" else None
    if core is not None and ids.size:
        i_t = "i32" if ids.dtype == np.int32 else "i64"
        w_t = "f32" if weights.dtype == np.float32 else "f64"
        fn = getattr(core, f"vote_{i_t}_{w_t}_i32")
        out = fn(
            np.ascontiguousarray(ids.reshape(-1, k), np.int32 if i_t == "i32" else np.int64),
            np.ascontiguousarray(weights.reshape(-1, k)),
            np.ascontiguousarray(labels, np.int32),
        )
        return out.reshape(*lead, labels.shape[1])
    weights = weights.astype(np.float64)
    ids2 = ids.reshape(-1, k)
    w2 = weights.reshape(-1, k)
    n_levels = labels.shape[1]
    by_level = [np.ascontiguousarray(labels[:, lvl]) for lvl in range(n_levels)]  # contiguous gathers
    out = np.full((ids2.shape[0], n_levels), -1, np.int32)
    for lo in range(0, ids2.shape[0], chunk):
        i, w = ids2[lo : lo + chunk], w2[lo : lo + chunk]
        eligible = i >= 0
        safe = np.where(eligible, i, 0)
        rows = np.arange(i.shape[0])
        for lvl in range(n_levels):
            lab = np.where(eligible, by_level[lvl][safe], -1)  # [P, K]
            ok = lab >= 0
            wk = np.where(ok, w, 0.0)
            # The label of the first labelled contributor wins outright when it holds at least half of
            # the labelled weight (ties go to the earlier contributor); only the other pixels need
            # score[p, j] = summed weight of the contributors sharing contributor j's label.
            first = lab[rows, ok.argmax(axis=1)]
            pick = np.where(ok.any(axis=1), first, -1)
            share = np.where(lab == first[:, None], wk, 0.0).sum(axis=1)
            hard = np.flatnonzero(2.0 * share < wk.sum(axis=1))
            if hard.size:
                lh, wh = lab[hard], wk[hard]
                score = np.empty(wh.shape, np.float64)
                for j in range(k):
                    np.sum(np.where(lh == lh[:, j : j + 1], wh, 0.0), axis=1, out=score[:, j])
                score = np.where(lh >= 0, score, -1.0)
                pick[hard] = lh[np.arange(hard.size), score.argmax(axis=1)]
            out[lo : lo + chunk, lvl] = pick
            eligible &= lab == pick[:, None]
    return out.reshape(*lead, n_levels)


def render_topk(splats, view, top_k: int):
    """``ids [H,W,K]``, ``weights [H,W,K]``, ``alpha [H,W]`` (numpy) of one view at its size:
    :func:`h2g_points.train.views.render_topk` with the camera handed over in float64."""
    from h2g_points.train import views

    ids, weights, alpha = views.render_topk(splats, view, top_k, camera_dtype=torch.float64)
    return ids.numpy(), weights.numpy(), alpha.numpy()


def label_maps(ids, weights, alpha, labels, min_alpha: float) -> np.ndarray:
    """uint16 [L, H, W] label maps (node id + 1, 0 = none) from a view's top-K contributors."""
    voted = vote_labels(ids, weights, labels)  # [H, W, L]
    voted[np.asarray(alpha) < min_alpha] = -1
    return np.moveaxis(voted + 1, -1, 0).astype(np.uint16)


def render_view_levels(splats, labels: np.ndarray, view, cfg) -> np.ndarray:
    """uint16 [L, H, W] label maps of one view (``cfg``: the ``export`` section)."""
    ids, weights, alpha = render_topk(splats, view, cfg.render_top_k)
    return label_maps(ids, weights, alpha, labels, cfg.render_min_alpha)
