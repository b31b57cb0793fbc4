"""Per-splat features lifted from the rays they render: the field the later stages use.

The grouping losses act on ray features, each a weighted mean of its top-K splats' vectors
(:mod:`h2g_points.train.field`). A mean can be right while its terms are not: a splat that is the
fifth contributor of all its rays gets a small share of their gradients and keeps a vector near its
initialisation, and two splats of one ray can deviate in opposite directions. The rays are what the
supervision constrains, so a splat's feature for clustering is read back from them: with the
normalised, detached weights ``w_ri`` of splat ``i`` in supervised ray ``r`` (the rays training draws
from: labelled pixels of the training views with alpha >= ``grouping.min_alpha``), over all such rays
of all training views,

    W_i = sum_r w_ri                       (supervised weight: how many rays' worth the splat renders)
    h_i = sum_r w_ri h_r / W_i             (h_r = sum_k w_rk u_{id_rk}, the ray's pre-head feature)
    z_i = to_tangent(embed(h_i))           (the same head and projection as a ray)

This is the transpose of rendering applied to the rendered field (the learning-free uplifting of
LUDVIG, Marrie et al. 2024, applied to the trained field): it needs no training and smooths a splat's
vector over the splats it renders with. Splats with ``W_i = 0`` (never a top-K contributor of a
supervised ray: hidden surfaces, floaters outside every labelled pixel) keep their own vector and are
marked by their weight; the export does not cluster them (:mod:`h2g_points.export.propagate`).

The lifted vectors ``h_i`` are saved as ``lifted_u``; with ``grouping.field: lifted`` (the default)
:meth:`~h2g_points.train.field.GroupingField.load` renders with them, so the evaluation, the
queries and the pictures see the same field whose per-splat features the export clusters.
``docs/METHOD.md`` has the measurements that made both defaults (``grouping.field``,
``export.features``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class LiftedFeatures:
    tangent: np.ndarray  # float32 [N, D]: z_i (the table's own feature where weight == 0)
    vectors: np.ndarray  # float32 [N, d]: h_i, the lifted per-splat vectors (the table's where weight == 0)
    weight: np.ndarray  # float32 [N]: W_i, in rays
    # the supervision seen through the splats: for every training view and every (splat, 2D leaf)
    # pair, the summed normalised top-K weight of the view's supervised rays of that leaf on that
    # splat (what the export's level rule 'supervision' compares its groups with)
    views: list[str]  # view stems, indexed by pair_view
    pair_view: np.ndarray  # int32 [Q]
    pair_splat: np.ndarray  # int32 [Q]
    pair_leaf: np.ndarray  # int32 [Q]
    pair_weight: np.ndarray  # float32 [Q]


@torch.no_grad()
def lift_to_splats(field, splats, scene, work, cfg, chunk: int = 1 << 16) -> LiftedFeatures:
    """Lift the trained field's ray features onto the splats (see the module docstring)."""
    from h2g_points.supervision import load_supervision
    from h2g_points.train._kernels import scatter_rows
    from h2g_points.train.field import normalise_weights
    from h2g_points.train.views import render_topk
    from h2g_points.utils.progress import progress

    g = cfg.grouping
    n, d = field.num_splats, field.splat_dim
    rendered = g.lift_weights == "rendered"
    weight = torch.zeros(n, dtype=torch.float64)
    denom = torch.zeros(n, dtype=torch.float64) if rendered else weight  # the lift's denominator
    acc = torch.zeros(n, d, dtype=torch.float64)
    u = field.u.detach()
    stems: list[str] = []
    pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for view in progress(scene.train_views, desc="grouping: lifting ray features", unit="view"):
        path = work.supervision_file(view.stem)
        if not path.exists():
            continue
        ids, w, alpha = render_topk(splats, view, top_k=g.top_k)
        sup = load_supervision(path)
        if sup.leaf_labels.shape != tuple(alpha.shape):
            continue  # build_ray_pools has already refused a mismatched file
        leaf = torch.from_numpy(np.asarray(sup.leaf_labels, dtype=np.int64))
        valid = ((leaf >= 0) & (alpha >= g.min_alpha) & (ids[..., 0] >= 0)).reshape(-1)
        ids = ids.reshape(-1, g.top_k)[valid]
        raw = w.reshape(-1, g.top_k)[valid]
        w = normalise_weights(raw, ids)
        pairs.append(_leaf_pairs(ids, w, leaf.reshape(-1)[valid]))
        stems.append(view.stem)
        for lo in range(0, ids.shape[0], chunk):
            i, wi = ids[lo : lo + chunk], w[lo : lo + chunk]
            h = F.embedding_bag(i.clamp_min(0), u, per_sample_weights=wi.to(u.dtype), mode="sum").double()
            # acc[i] += a_ri h_r, denom[i] += a_ri and weight[i] += w_ri over every (ray, contributor),
            # a_ri = w_ri or the compositing weight (grouping.lift_weights); padding -> row n
            local, w64 = torch.where(i >= 0, i, n), wi.double()
            ones = h.new_ones(h.shape[0], 1)
            weight += scatter_rows(ones, local, w64, n)[:, 0]
            if rendered:
                w64 = torch.where(i >= 0, raw[lo : lo + chunk], 0.0).double()
                denom += scatter_rows(ones, local, w64, n)[:, 0]
            acc += scatter_rows(h, local, w64, n)
    seen = (weight > 0) & (denom > 0)
    h_lift = u.clone()
    h_lift[seen] = (acc[seen] / denom[seen].unsqueeze(1)).to(u.dtype)
    out = []
    for lo in range(0, n, chunk):
        out.append(field.to_tangent(field.embed(h_lift[lo : lo + chunk])))
    tangent = torch.cat(out) if out else torch.zeros(0, field.feature_dim)
    cat = [np.concatenate(x) if x else np.zeros(0) for x in zip(*pairs)] if pairs else [np.zeros(0)] * 3
    return LiftedFeatures(
        tangent=tangent.numpy().astype(np.float32),
        vectors=h_lift.numpy().astype(np.float32),
        weight=weight.numpy().astype(np.float32),
        views=stems,
        pair_view=np.concatenate([np.full(len(p[0]), i, np.int32) for i, p in enumerate(pairs)])
        if pairs
        else np.zeros(0, np.int32),
        pair_splat=cat[0].astype(np.int32),
        pair_leaf=cat[1].astype(np.int32),
        pair_weight=cat[2].astype(np.float32),
    )


def _leaf_pairs(ids: torch.Tensor, w: torch.Tensor, leaf: torch.Tensor, span: int = 1 << 22):
    """(splat, leaf, summed weight) over the distinct pairs of rays ``ids [P, K]``, ``w [P, K]``
    (normalised) and their leaf labels ``leaf [P]``, in ascending (splat, leaf) order."""
    ids_np = ids.numpy()
    if ids_np.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    lf = leaf.numpy().astype(np.int64)
    n_leaf = int(lf.max()) + 1
    top = (int(ids_np.max()) + 1) * n_leaf  # keys s * n_leaf + leaf are < top; padding gets key top
    key = np.where(ids_np >= 0, ids_np.astype(np.int64) * n_leaf + lf[:, None], top).reshape(-1)
    wt = w.numpy().astype(np.float64).reshape(-1)
    # the distinct keys in ascending order and their summed weights, by counts over ranges of keys
    # (what np.unique with return_inverse and a bincount give, in the same summation order, in
    # O(entries) instead of a sort)
    keys, tots = [], []
    for base in range(0, top, span):
        size = min(span, top - base)
        if top <= span:
            kp, wp = key, wt
        else:
            part = (key >= base) & (key < base + size)
            kp, wp = key[part] - base, wt[part]
        there = np.flatnonzero(np.bincount(kp, minlength=size + 1)[:size])
        keys.append(there + base)
        tots.append(np.bincount(kp, weights=wp, minlength=size + 1)[there])
    key = np.concatenate(keys)
    return key // n_leaf, key % n_leaf, np.concatenate(tots)
