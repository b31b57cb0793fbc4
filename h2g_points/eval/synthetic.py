"""The synthetic scenes' ground truth (``SCENE/gt/``, docs/INTERFACES.md) as evaluation inputs.

- ``gt/hierarchy.json``: level names (level 0 coarsest) and the nodes.
- ``gt/masks/<stem>/level_<k>.png``: uint16 label maps (node id, 0 = none): every node visible in a
  view with at least ``min_pixels`` pixels is a ground-truth group of that view (group recall).
- ``gt/point_labels.npz``: labelled points; 3D Completeness queries are drawn from them
  (:func:`build_queries`), preferring points whose groups differ between levels: a point seen in
  ``n_views`` views (inside the image, in front of the camera,
  and the label maps at its pixel showing its own node at every labelled level, i.e. not occluded),
  the query pixel its projection in each view, and the masks the nodes that contain it at each level.
  :func:`write_garfield_annotations` writes such queries in GARField's layout, so that the same reader
  serves the synthetic scenes and GARField's benchmark.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.eval.garfield import project


def is_synthetic_gt(folder: str | os.PathLike) -> bool:
    return (Path(folder) / "hierarchy.json").exists()


def read_hierarchy(gt_dir: str | os.PathLike) -> dict:
    path = Path(gt_dir) / "hierarchy.json"
    if not path.exists():
        raise InputError(f"{path}: file not found (a synthetic scene's gt/ folder has one)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(data, dict) or not isinstance(data.get("levels"), list) or not data["levels"]:
        raise InputError(f"{path}: expected {{'levels': [names...], 'nodes': [...]}}")
    if not isinstance(data.get("nodes", []), list):
        raise InputError(f"{path}: 'nodes' must be a list")
    return data


def read_label_map(gt_dir: str | os.PathLike, stem: str, level: int, shape: tuple[int, int] | None = None):
    """uint16 [H, W] label map of one view and level."""
    import cv2

    path = Path(gt_dir) / "masks" / stem / f"level_{level}.png"
    if not path.exists():
        raise InputError(f"{path}: file not found (ground-truth mask of view {stem}, level {level})")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise InputError(
            f"{path}: expected a single-channel label PNG, got {None if img is None else img.shape}"
        )
    if shape is not None and img.shape != tuple(shape):
        raise InputError(
            f"{path}: expected {shape[1]}x{shape[0]} pixels (the view's size), got {img.shape[1]}x{img.shape[0]}"
        )
    return img.astype(np.int64)


def view_label_maps(gt_dir, stem: str, n_levels: int, shape=None) -> np.ndarray:
    """int64 [L, H, W] label maps of a view."""
    return np.stack([read_label_map(gt_dir, stem, k, shape) for k in range(n_levels)])


def view_groups(label_maps: np.ndarray, min_pixels: int = 1) -> list[tuple[int, int, np.ndarray]]:
    """(level, node id, bool mask [H, W]) of every node with >= min_pixels pixels in the view."""
    out = []
    for k in range(label_maps.shape[0]):
        ids, counts = np.unique(label_maps[k], return_counts=True)
        for i, c in zip(ids, counts):
            if i > 0 and c >= min_pixels:
                out.append((k, int(i), label_maps[k] == i))
    return out


@dataclass
class SyntheticQuery:
    point: int  # index into the GT points
    views: list[int]  # indices into the cameras
    clicks: list[tuple[float, float]]
    masks: dict[int, list[np.ndarray | None]]  # level -> per chosen view


def build_queries(
    cameras: Sequence,
    label_maps: Callable[[int], np.ndarray],
    gt_xyz: np.ndarray,
    gt_labels: np.ndarray,
    *,
    n_queries: int = 5,
    n_views: int = 3,
    seed: int = 0,
    min_levels: int = 2,
) -> list[SyntheticQuery]:
    """Draw up to ``n_queries`` query points (distinct finest nodes) seen unoccluded in ``n_views`` views.

    cameras: objects with ``K``, ``cam_from_world``, ``width``, ``height``; label_maps(i) -> [L, H, W]
    of camera i. Fewer queries come back when the scene does not have enough visible points.
    """
    xyz = np.asarray(gt_xyz, dtype=np.float64)
    labels = np.asarray(gt_labels, dtype=np.int64)
    n_levels = labels.shape[1]
    need = min(min_levels, n_levels)
    cand = np.flatnonzero((labels > 0).sum(axis=1) >= need)
    if cand.size == 0 or n_queries == 0:
        return []
    maps = [label_maps(i) for i in range(len(cameras))]
    seen = np.zeros((cand.size, len(cameras)), dtype=bool)
    pix = np.zeros((cand.size, len(cameras), 2))
    for v, cam in enumerate(cameras):
        uv, z = project(xyz[cand], cam.K, cam.cam_from_world)
        col = np.floor(uv[:, 0])
        row = np.floor(uv[:, 1])
        ok = (z > 0) & np.isfinite(col) & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        r, c = row[ok].astype(np.int64), col[ok].astype(np.int64)
        lab = labels[cand[ok]]  # [n, L]
        at = maps[v][:, r, c].T  # [n, L]
        match = np.all((lab == 0) | (at == lab), axis=1)
        idx = np.flatnonzero(ok)[match]
        seen[idx, v] = True
        pix[idx, v] = uv[ok][match]
    rng = np.random.default_rng(seed)
    # prefer points whose groups differ between levels (by their GT point counts), then at random
    distinct = np.zeros(cand.size, dtype=np.int64)
    sizes = np.zeros((cand.size, n_levels), dtype=np.int64)
    for k in range(n_levels):
        ids, inv, counts = np.unique(labels[:, k], return_inverse=True, return_counts=True)
        sizes[:, k] = np.where(labels[cand, k] > 0, counts[inv[cand]], 0)
    for i in range(cand.size):
        distinct[i] = np.unique(sizes[i][sizes[i] > 0]).size
    order = np.lexsort((rng.permutation(cand.size), -distinct))
    used_leaf: set[int] = set()
    out: list[SyntheticQuery] = []
    for o in order:
        if len(out) >= n_queries:
            break
        views = np.flatnonzero(seen[o])
        if views.size < n_views:
            continue
        p = int(cand[o])
        finest = int(labels[p][labels[p] > 0][-1])
        if finest in used_leaf:
            continue
        used_leaf.add(finest)
        chosen = np.sort(rng.choice(views, n_views, replace=False))
        masks = {k: [maps[v][k] == labels[p, k] for v in chosen] for k in range(n_levels) if labels[p, k] > 0}
        out.append(
            SyntheticQuery(
                point=p,
                views=[int(v) for v in chosen],
                clicks=[(float(pix[o, v, 0]), float(pix[o, v, 1])) for v in chosen],
                masks=masks,
            )
        )
    return out


def scene_eval_views(scene, which: str = "held-out", at_least: int = 1) -> list:
    """The views of a loaded scene that are evaluated: 'held-out' gives the test views (all views when
    there are fewer than ``at_least`` of them), 'all' every view."""
    if which == "all":
        return list(scene.views)
    test = list(getattr(scene, "test_views", []) or [])
    return test if len(test) >= at_least else list(scene.views)


def write_garfield_annotations(
    scene_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    queries: int = 5,
    n_views: int = 3,
    views: str = "held-out",
    seed: int = 0,
    cameras: Sequence | None = None,
) -> list[Path]:
    """Write 3D Completeness queries of a synthetic scene in GARField's layout.

    One folder ``out_dir/query_<i>/`` per query, each with camera_path.json, groundtruth.json
    (RLE masks; category id = level, name = the level's name), experiment_info.json and an identity
    colmap_from_garfield.json (the camera path is written in the COLMAP frame). ``cameras`` defaults to
    the scene's evaluation views (``h2g_points.scene.load_scene``). Returns the folders.
    """
    from h2g_points.eval.garfield import write_query_set
    from h2g_points.eval.points import read_point_labels

    scene_dir = Path(scene_dir)
    gt_dir = scene_dir / "gt"
    hier = read_hierarchy(gt_dir)
    names = {k: str(n) for k, n in enumerate(hier["levels"])}
    if cameras is None:
        from h2g_points.scene import load_scene

        cameras = scene_eval_views(load_scene(scene_dir, None), views, at_least=n_views)
    xyz, labels = read_point_labels(gt_dir / "point_labels.npz")
    if labels.shape[1] != len(names):
        raise InputError(
            f"{gt_dir / 'point_labels.npz'}: labels has {labels.shape[1]} levels, hierarchy.json {len(names)}"
        )
    qs = build_queries(
        cameras,
        lambda i: view_label_maps(gt_dir, cameras[i].stem, len(names), (cameras[i].height, cameras[i].width)),
        xyz,
        labels,
        n_queries=queries,
        n_views=n_views,
        seed=seed,
    )
    if not qs:
        raise InputError(
            f"{scene_dir}: no ground-truth point is seen unoccluded in {n_views} of the {len(cameras)} views; "
            "use more views (--set eval.views=all) or fewer query views"
        )
    out = []
    for i, q in enumerate(qs):
        folder = Path(out_dir) / f"query_{i}"
        write_query_set(folder, [cameras[v] for v in q.views], q.clicks, q.masks, names)
        out.append(folder)
    return out
