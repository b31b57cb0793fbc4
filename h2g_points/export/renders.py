"""``h2g-points render-levels OUT``: per-view label maps of every level, rendered through the splats.

For every view and level k: ``OUT/renders/<stem>/level_<k>.png``, a uint16 label map with
value = node id + 1 (the ids of ``OUT/export/hierarchy.json``) and 0 = none, and
``OUT/renders/<stem>/overlay_level_<k>.png``, the photo with the groups' colours over it.

A pixel's label at level 0 is the label with the largest summed compositing weight among its top-K
contributors (``export.render_top_k``); at level k + 1 the same among the contributors inside the
group chosen at level k, so a pixel's labels are nested across levels as the splats' are. Pixels
whose rendered alpha is below ``export.render_min_alpha`` (or whose contributors are all
unassigned) get 0.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from h2g_points.errors import InputError


def vote_labels(ids: np.ndarray, weights: np.ndarray, labels: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Per pixel, coarse to fine: the label with the largest summed weight among the top-K contributors.

    ids int [..., K] (-1 padding), weights float [..., K], labels int [N, L] (-1 unassigned)
    -> int32 [..., L], -1 where no contributor has a label. At level k + 1 only the contributors
    inside the group chosen at level k vote, so the labels of a pixel are nested like the splats'.
    """
    ids = np.asarray(ids)
    weights = np.asarray(weights, np.float64)
    labels = np.asarray(labels)
    if ids.shape != weights.shape:
        raise InputError(
            f"ids and weights must have one shape, got {list(ids.shape)} and {list(weights.shape)}"
        )
    lead, k = ids.shape[:-1], ids.shape[-1]
    ids2 = ids.reshape(-1, k)
    w2 = weights.reshape(-1, k)
    n_levels = labels.shape[1]
    out = np.full((ids2.shape[0], n_levels), -1, np.int32)
    for lo in range(0, ids2.shape[0], chunk):
        i, w = ids2[lo : lo + chunk], w2[lo : lo + chunk]
        eligible = i >= 0
        safe = np.where(eligible, i, 0)
        rows = np.arange(i.shape[0])
        for lvl in range(n_levels):
            lab = np.where(eligible, labels[safe, lvl], -1)  # [P, K]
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
    """``ids [H,W,K]``, ``weights [H,W,K]``, ``alpha [H,W]`` (numpy) of one view at its size."""
    from h2g_points.render import core_available, rasterize

    dtype = splats.means.dtype
    cam = torch.as_tensor(np.asarray(view.cam_from_world, np.float64), dtype=torch.float64)
    K = torch.as_tensor(np.asarray(view.K, np.float64), dtype=torch.float64)
    ones = torch.ones(len(splats), 1, dtype=dtype)
    with torch.no_grad():
        out = rasterize(
            splats.means,
            splats.quats,
            splats.scales,
            splats.opacities,
            ones,
            cam,
            K,
            int(view.width),
            int(view.height),
            top_k=top_k,
            backend="cpp" if core_available() else "torch",
        )
    return out.ids.numpy(), out.weights.numpy(), out.alpha.numpy()


def label_maps(ids, weights, alpha, labels, min_alpha: float) -> np.ndarray:
    """uint16 [L, H, W] label maps (node id + 1, 0 = none) from a view's top-K contributors."""
    voted = vote_labels(ids, weights, labels)  # [H, W, L]
    voted[np.asarray(alpha) < min_alpha] = -1
    return np.moveaxis(voted + 1, -1, 0).astype(np.uint16)


def overlay(image: np.ndarray, label_map: np.ndarray, opacity: float) -> np.ndarray:
    """The photo (uint8 [H, W, 3]) with group colours blended in where the label map is > 0."""
    from h2g_points.export.palette import group_colors

    img = np.asarray(image, np.float64)
    lab = np.asarray(label_map).astype(np.int64) - 1
    col = group_colors(lab).astype(np.float64)
    mix = np.where((lab >= 0)[..., None], (1 - opacity) * img + opacity * col, img)
    return np.clip(np.round(mix), 0, 255).astype(np.uint8)


def render_view_levels(splats, labels: np.ndarray, view, cfg) -> np.ndarray:
    """uint16 [L, H, W] label maps of one view (``cfg``: the ``export`` section)."""
    ids, weights, alpha = render_topk(splats, view, cfg.render_top_k)
    return label_maps(ids, weights, alpha, labels, cfg.render_min_alpha)


def select_views(scene, which: str) -> list:
    if which == "all":
        return list(scene.views)
    if which == "train":
        return list(scene.train_views)
    if which == "held-out":
        return list(scene.test_views)
    raise InputError(f"--views: expected all, held-out or train, got {which!r}")


def render_levels(out: str | os.PathLike, cfg=None, views: str = "all") -> list[Path]:
    """Write every view's label maps and overlays under ``OUT/renders/`` (see module doc)."""
    from h2g_points.config import Config, apply_num_threads
    from h2g_points.export.query import load_export
    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats
    from h2g_points.utils.io import atomic_write_image
    from h2g_points.utils.progress import progress

    cfg = cfg or Config()
    apply_num_threads(cfg)
    o = OutDir(out)
    scene_dir, work = o.read_binding()
    exported = load_export(o.root)
    splats = Splats.load(WorkDir(work).splats_file)
    if len(splats) != exported.num_splats:
        raise InputError(
            f"{WorkDir(work).splats_file}: {len(splats)} splats, but {o.features} was exported from {exported.num_splats}; rerun 'h2g-points export'"
        )
    scene = load_scene(scene_dir, cfg.scene)
    chosen = select_views(scene, views)
    if not chosen:
        raise InputError(f"--views {views}: the scene at {scene_dir} has no such views")
    # splats left out of the export (non-finite) cannot be rendered; they get no label
    keep = exported.exported
    if not keep.all():
        index = np.flatnonzero(keep)
        splats = splats.subset(torch.from_numpy(index))
        labels = exported.labels[index]
    else:
        labels = exported.labels
    written: list[Path] = []
    for view in progress(chosen, desc="render-levels"):
        maps = render_view_levels(splats, labels, view, cfg.export)
        image = view.image
        for k in range(maps.shape[0]):
            written.append(atomic_write_image(o.render_label(view.stem, k), maps[k]))
            written.append(
                atomic_write_image(
                    o.render_overlay(view.stem, k), overlay(image, maps[k], cfg.export.overlay_opacity)
                )
            )
    return written
