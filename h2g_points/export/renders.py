"""``h2g-points render-levels OUT``: per-view label maps of every level, rendered through the splats.

For every view and level k: ``OUT/renders/<stem>/level_<k>.png``, a uint16 label map with
value = node id + 1 (the ids of ``OUT/export/hierarchy.json``) and 0 = none, and
``OUT/renders/<stem>/overlay_level_<k>.png``, the photo with the groups' colours over it.

The labels of a pixel are voted by its top-K contributors (:mod:`h2g_points.export.pixel_labels`);
pixels without a label get 0.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from h2g_points.errors import InputError
from h2g_points.export.pixel_labels import label_maps, render_topk, render_view_levels, vote_labels

__all__ = [
    "label_maps",
    "overlay",
    "render_levels",
    "render_topk",
    "render_view_levels",
    "select_views",
    "vote_labels",
]


def overlay(image: np.ndarray, label_map: np.ndarray, opacity: float) -> np.ndarray:
    """The photo (uint8 [H, W, 3]) with group colours blended in where the label map is > 0
    (``cv2.addWeighted``: the blend rounded to the nearest integer)."""
    import cv2

    from h2g_points.utils.palette import group_colors

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    lab = np.asarray(label_map).astype(np.int64)
    held = lab > 0
    if not held.any():
        return img.copy()
    lut = np.zeros((int(lab.max()) + 1, 3), np.uint8)  # label map value (id + 1) -> colour
    lut[1:] = group_colors(np.arange(lut.shape[0] - 1))
    mix = cv2.addWeighted(img, 1.0 - opacity, lut[lab], opacity, 0.0)
    return np.where(held[..., None], mix, img)


def select_views(scene, which: str) -> list:
    if which == "all":
        return list(scene.views)
    if which == "train":
        return list(scene.train_views)
    if which == "held-out":
        return list(scene.test_views)
    raise InputError(f"--views: expected all, held-out or train, got {which!r}")


def render_levels(out: str | os.PathLike, cfg=None, views: str = "all") -> list[Path]:
    """Write every view's label maps and overlays under ``OUT/renders/`` (see module doc).

    ``OUT/renders`` is rebuilt as a unit (:class:`h2g_points.export.manifest.RendersStage`): views
    rendered earlier from the same export with the same settings are kept (and not rendered again),
    the others are dropped, and the new folder replaces the old one at the end. The export must be
    whole and made from the work folder's current splats."""
    from h2g_points.config import Config, apply_num_threads
    from h2g_points.export.manifest import (
        RendersStage,
        check_export_inputs,
        read_renders_manifest,
        render_fingerprint,
        reusable_views,
    )
    from h2g_points.export.query import load_export
    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats
    from h2g_points.utils.io import atomic_write_image, check_writable
    from h2g_points.utils.log import note
    from h2g_points.utils.progress import progress

    cfg = cfg or Config()
    apply_num_threads(cfg)
    o = OutDir(out)
    scene_dir, work = o.read_binding()
    exported = load_export(o.root)
    check_export_inputs(exported.manifest, WorkDir(work), o)
    splats = Splats.load(WorkDir(work).splats_file)
    if len(splats) != exported.num_splats:
        raise InputError(
            f"{WorkDir(work).splats_file}: {len(splats)} splats, but {o.features} was exported from {exported.num_splats}; rerun 'h2g-points export'"
        )
    scene = load_scene(scene_dir, cfg.scene)
    chosen = select_views(scene, views)
    if not chosen:
        raise InputError(f"--views {views}: the scene at {scene_dir} has no such views")
    check_writable(o.renders_dir, "renders folder")
    fp = render_fingerprint(cfg, exported.manifest["content_id"], scene)
    kept = reusable_views(o, fp)
    todo = [v for v in chosen if v.stem not in kept]
    if len(todo) < len(chosen):
        note(
            f"render-levels: {len(chosen) - len(todo)} of {len(chosen)} views already rendered from this export, reused"
        )
    written = [
        p
        for v in chosen
        for k in range(exported.num_levels)
        for p in (o.render_label(v.stem, k), o.render_overlay(v.stem, k))
    ]
    listed = read_renders_manifest(o)
    if not todo and listed is not None and len(listed["views"]) == len(kept):
        return written  # OUT/renders is current: nothing to render, nothing stale
    # splats left out of the export (non-finite) cannot be rendered; they get no label
    keep = exported.exported
    if not keep.all():
        index = np.flatnonzero(keep)
        splats = splats.subset(torch.from_numpy(index))
        labels = exported.labels[index]
    else:
        labels = exported.labels

    def write_view(view, maps: np.ndarray) -> None:
        image = view.image
        for k in range(maps.shape[0]):
            atomic_write_image(stage.label(view.stem, k), maps[k])
            atomic_write_image(
                stage.overlay(view.stem, k), overlay(image, maps[k], cfg.export.overlay_opacity)
            )
        stage.done(view.stem)

    stage = RendersStage(o)  # OUT/.renders.new-<pid>.tmp, swapped in for OUT/renders at the end
    try:
        for stem, files in kept.items():
            stage.reuse(stem, files)
        # a view's PNGs are encoded (OpenCV releases the GIL) while the next view renders; one view
        # in flight at a time, so memory stays that of two views' label maps
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending = None
            for view in progress(todo, desc="render-levels"):
                maps = render_view_levels(splats, labels, view, cfg.export)
                if pending is not None:
                    pending.result()
                pending = pool.submit(write_view, view, maps)
            if pending is not None:
                pending.result()
        stage.commit(fp)
    finally:
        stage.discard()
    return written
