"""Where the hierarchy is lost: the ceiling at every step from the 2D trees to the named levels.

    chain = quality_chain(scene_dir, work_dir, out_dir, cfg)   # a synthetic scene and a finished run
    print(chain_table([chain]))

For a synthetic scene (``SCENE/gt/``) and a finished run (``WORK``: supervision, splats, grouping
features; ``OUT``: the export), per ground-truth level (group, object, part), the best IoU that each
step of the chain still allows, every ground-truth region counted once per view (2D steps) or once
(3D steps):

1. ``2d_tree``: per training view and GT region, the best IoU of any node of that view's supervision
   forest (a node's mask is the union of its leaves);
2. ``ray_ball``: per held-out view and GT region, the best IoU of a ball around the region's mean
   rendered tangent feature, over every radius (the Completeness query with an oracle centre);
3. ``splat_ball``: the same in 3D over the splats matched to GT points (each splat takes the labels of
   its nearest GT point within 3x the GT points' median spacing, as :mod:`h2g_points.eval.points`)
   and the per-splat features the export clusters (``lifted`` in features.npz when present, with the
   splats below ``export.min_weight`` given their clustered neighbours' features, as the export
   gives them their groups); ``table_ball`` beside the chain: the trained per-splat vectors;
4. ``tree_node``: the best node of the exported tree (``hierarchy.json``, every node);
5. ``level_any`` / ``level_same``: the best exported group of any named level / of the same level.

``keep`` (:func:`chain_table`) is the ratio of a step's mean to the step before it. Coverage: per
splat, the total top-K compositing weight it receives over the supervised rays of all training views
(the rays the grouping stage trains on), how many splats get none or little of it, and how far they
lie from the GT surface. ``python -m tools.diagnose_quality`` makes runs and writes the tables.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from h2g_points.trees import ParentTree

STEPS = ("2d_tree", "ray_ball", "splat_ball", "tree_node", "level_any", "level_same")
EXTRA = ("table_ball",)  # reported beside the chain


# ----------------------------------------------------------------------------------------------
# small exact helpers


def best_ball_iou(dist: np.ndarray, inside: np.ndarray) -> float:
    """Best IoU of ``dist <= r`` with the bool mask ``inside`` over every radius r (exact, one sort)."""
    order = np.argsort(dist, kind="stable")
    g = inside[order]
    n_in = int(g.sum())
    if n_in == 0:
        return 0.0
    tp = np.cumsum(g)
    pred = np.arange(1, g.size + 1)
    # cut only where the distance changes (ties go together)
    d = dist[order]
    last = np.ones(g.size, bool)
    last[:-1] = d[1:] != d[:-1]
    iou = tp[last] / (pred[last] + n_in - tp[last])
    return float(iou.max())


def best_node_iou(member_counts: np.ndarray, node_sizes: np.ndarray, region_size: float) -> float:
    """Best IoU over nodes, given each node's overlap with the region and its size."""
    union = node_sizes + region_size - member_counts
    iou = np.where(union > 0, member_counts / np.maximum(union, 1e-12), 0.0)
    return float(iou.max()) if iou.size else 0.0


# ----------------------------------------------------------------------------------------------
# the steps


def step_2d(scene, work, gt_dir: Path, n_levels: int, min_pixels: int) -> dict[int, list[float]]:
    from h2g_points.eval.synthetic import view_label_maps
    from h2g_points.supervision import load_supervision

    out: dict[int, list[float]] = {k: [] for k in range(n_levels)}
    for view in scene.train_views:
        path = work.supervision_file(view.stem)
        if not path.exists():
            continue
        sup = load_supervision(path)
        leaves = np.asarray(sup.leaf_labels).ravel()
        n_leaves = sup.n_leaves
        maps = view_label_maps(gt_dir, view.stem, n_levels, sup.leaf_labels.shape)
        if n_leaves == 0:
            for k in range(n_levels):
                ids, counts = np.unique(maps[k], return_counts=True)
                out[k] += [0.0] * int(((ids > 0) & (counts >= min_pixels)).sum())
            continue
        member = ParentTree(np.asarray(sup.parents), n_leaves).leaf_sets().astype(np.float64)
        lab = leaves >= 0
        leaf_area = np.bincount(leaves[lab], minlength=n_leaves).astype(np.float64)
        node_area = member @ leaf_area
        for k in range(n_levels):
            g = maps[k].ravel()
            ids, counts = np.unique(g[g > 0], return_counts=True)
            for gid, cnt in zip(ids, counts):
                if cnt < min_pixels:
                    continue
                inter_leaf = np.bincount(leaves[lab & (g == gid)], minlength=n_leaves).astype(np.float64)
                out[k].append(best_node_iou(member @ inter_leaf, node_area, float(cnt)))
    return out


def step_rays(scene, work, splats, gt_dir: Path, n_levels: int, min_pixels: int, top_k: int):
    from h2g_points.eval.synthetic import view_label_maps
    from h2g_points.train.field import GroupingField

    field = GroupingField.load(work.root)
    out: dict[int, list[float]] = {k: [] for k in range(n_levels)}
    views = scene.test_views or scene.views
    for view in views:
        z, _ = field.render_tangent(view, splats, top_k=top_k)
        z = z.numpy().reshape(-1, z.shape[-1]).astype(np.float64)
        maps = view_label_maps(gt_dir, view.stem, n_levels, (view.height, view.width))
        for k in range(n_levels):
            g = maps[k].ravel()
            ids, counts = np.unique(g[g > 0], return_counts=True)
            for gid, cnt in zip(ids, counts):
                if cnt < min_pixels:
                    continue
                inside = g == gid
                centre = z[inside].mean(axis=0)
                dist = ((z - centre) ** 2).sum(axis=1)
                out[k].append(best_ball_iou(dist, inside))
    return out


def match_splats(xyz: np.ndarray, gt_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(matched bool [N], index of the nearest GT point [N], distance [N])."""
    from scipy.spatial import cKDTree

    from h2g_points.eval.points import auto_match_distance

    cut = auto_match_distance(gt_xyz)
    finite = np.isfinite(xyz).all(axis=1)
    d = np.full(xyz.shape[0], np.inf)
    j = np.zeros(xyz.shape[0], np.int64)
    d[finite], j[finite] = cKDTree(gt_xyz).query(xyz[finite], k=1)
    return d <= cut, j, d


def step_splats(tangent: np.ndarray, gt_lab: np.ndarray, n_levels: int) -> dict[int, list[float]]:
    """``tangent`` [M, D] and ``gt_lab`` [M, L] of the matched splats."""
    out: dict[int, list[float]] = {k: [] for k in range(n_levels)}
    z = tangent.astype(np.float64)
    ok = np.isfinite(z).all(axis=1)
    for k in range(n_levels):
        g = gt_lab[:, k]
        for gid in np.unique(g[g > 0]):
            inside = (g == gid) & ok
            if not inside.any():
                out[k].append(0.0)
                continue
            centre = z[inside].mean(axis=0)
            dist = np.where(ok, ((np.where(ok[:, None], z, 0) - centre) ** 2).sum(axis=1), np.inf)
            out[k].append(best_ball_iou(dist, g == gid))
    return out


def step_tree(leaf: np.ndarray, parents: np.ndarray, gt_lab: np.ndarray, n_levels: int):
    """Best node of the exported tree: ``leaf`` [M] deepest node per matched splat (-1: none)."""
    m = parents.shape[0]
    order = np.argsort(ParentTree(parents).depths)[::-1]  # children before parents

    def up(counts: np.ndarray) -> np.ndarray:
        c = counts.copy()
        for node in order:
            p = parents[node]
            if p >= 0:
                c[p] += c[node]
        return c

    has = leaf >= 0
    node_size = up(np.bincount(leaf[has], minlength=m).astype(np.float64))
    out: dict[int, list[float]] = {k: [] for k in range(n_levels)}
    for k in range(n_levels):
        g = gt_lab[:, k]
        for gid in np.unique(g[g > 0]):
            inside = g == gid
            inter = up(np.bincount(leaf[has & inside], minlength=m).astype(np.float64))
            out[k].append(best_node_iou(inter, node_size, float(inside.sum())))
    return out


def coverage(scene, work, splats, cfg, gt_dist: np.ndarray, matched: np.ndarray) -> dict:
    """Top-K weight each splat receives over the supervised rays of the training views."""
    from h2g_points.supervision import load_supervision
    from h2g_points.train.views import render_topk

    g = cfg.grouping
    n = len(splats)
    weight = np.zeros(n)
    for view in scene.train_views:
        path = work.supervision_file(view.stem)
        if not path.exists():
            continue
        sup = load_supervision(path)
        ids, w, alpha = render_topk(splats, view, top_k=g.top_k)
        valid = (np.asarray(sup.leaf_labels) >= 0) & (alpha.numpy() >= g.min_alpha)
        ids = ids.numpy()[valid]
        w = w.numpy()[valid]
        w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
        sel = ids >= 0
        np.add.at(weight, ids[sel], w[sel])
    none = weight <= 0
    little = weight < 1.0  # less than one ray's worth of weight over all views
    near = gt_dist <= 0.01
    far = gt_dist > 0.03
    return {
        "splats": int(n),
        "no_weight": int(none.sum()),
        "under_one_ray": int(little.sum()),
        "matched": int(matched.sum()),
        "matched_no_weight": int((none & matched).sum()),
        "within_1cm": int(near.sum()),
        "beyond_3cm": int(far.sum()),
        "beyond_3cm_no_weight": int((far & none).sum()),
        "beyond_3cm_weight_share": float(weight[far].sum() / max(weight.sum(), 1e-12)),
        "median_weight_matched": float(np.median(weight[matched])) if matched.any() else 0.0,
    }


# ----------------------------------------------------------------------------------------------
# one run


def quality_chain(scene_dir: Path, work_dir: Path, out_dir: Path, cfg=None) -> dict:
    from h2g_points.config import load_config
    from h2g_points.eval.points import point_metrics, read_points_levels
    from h2g_points.eval.synthetic import read_hierarchy
    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats

    cfg = cfg or load_config(work_dir / "config.yaml" if (work_dir / "config.yaml").exists() else None)
    gt_dir = scene_dir / "gt"
    names = [str(n) for n in read_hierarchy(gt_dir)["levels"]]
    n_levels = len(names)
    scene = load_scene(scene_dir, cfg.scene)
    work, out = WorkDir(work_dir), OutDir(out_dir)
    splats = Splats.load(work.splats_file)
    min_px = cfg.eval.min_gt_pixels
    t0 = time.perf_counter()
    steps: dict[str, dict[int, list[float]]] = {}
    steps["2d_tree"] = step_2d(scene, work, gt_dir, n_levels, min_px)
    steps["ray_ball"] = step_rays(scene, work, splats, gt_dir, n_levels, min_px, cfg.export.render_top_k)

    with np.load(gt_dir / "point_labels.npz") as z:
        gt_xyz, gt_labels = z["xyz"].astype(np.float64), z["labels"].astype(np.int64)
    xyz = splats.means.numpy().astype(np.float64)
    matched, j, dist = match_splats(xyz, gt_xyz)
    gt_lab = gt_labels[j[matched]]
    with np.load(work.features_file) as z:
        table = z["tangent"]
        lifted = z["lifted"] if "lifted" in z.files else None
        weight = z["supervised_weight"] if "supervised_weight" in z.files else None
    feats = table if lifted is None else lifted
    if weight is not None:  # as the export: splats below min_weight take their neighbours' features
        from h2g_points.export.propagate import propagate_features

        feats = propagate_features(xyz, feats, weight < cfg.export.min_weight)
    steps["splat_ball"] = step_splats(feats[matched], gt_lab, n_levels)
    if lifted is not None:  # the per-splat table itself, for comparison (not a step of the chain)
        steps["table_ball"] = step_splats(table[matched], gt_lab, n_levels)

    hier = json.loads(out.hierarchy_json.read_text())
    parents = np.array([-1 if n["parent"] is None else n["parent"] for n in hier["nodes"]], np.int64)
    with np.load(out.features) as z:
        leaf = z["leaf"].astype(np.int64)
    steps["tree_node"] = step_tree(leaf[matched], parents, gt_lab, n_levels)

    pxyz, plab = read_points_levels(out.points_levels)
    pm = point_metrics(pxyz, plab, gt_xyz, gt_labels, level_names=names)
    steps["level_any"] = {k: list(pm["levels"][names[k]]["best_any"].values()) for k in range(n_levels)}
    if plab.shape[1] == n_levels:
        steps["level_same"] = {
            k: [float(v) for v in _same_level(pxyz, plab, gt_xyz, gt_labels, k)] for k in range(n_levels)
        }
    cov = coverage(scene, work, splats, cfg, dist, matched)
    means = {
        s: {names[k]: float(np.mean(v[k])) if v[k] else None for k in range(n_levels)}
        for s, v in steps.items()
    }
    groups = {names[k]: int(np.unique(gt_labels[:, k][gt_labels[:, k] > 0]).size) for k in range(n_levels)}
    exported = [int(np.unique(plab[:, k][plab[:, k] >= 0]).size) for k in range(plab.shape[1])]
    return {
        "scene": str(scene_dir),
        "work": str(work_dir),
        "out": str(out_dir),
        "levels": names,
        "means": means,
        "counts": {s: {names[k]: len(v[k]) for k in range(n_levels)} for s, v in steps.items()},
        "gt_groups": groups,
        "exported_groups": exported,
        "tree_nodes": int(parents.size),
        "coverage": cov,
        "seconds": time.perf_counter() - t0,
    }


def _same_level(pxyz, plab, gt_xyz, gt_labels, k: int) -> np.ndarray:
    from h2g_points.eval.points import point_metrics

    pm = point_metrics(pxyz, plab[:, k : k + 1], gt_xyz, gt_labels[:, k : k + 1])
    return np.asarray(list(pm["levels"]["level_0"]["best_any"].values()))


def chain_table(results: list[dict]) -> str:
    """Markdown: per step the mean over runs per level, the mean over levels and ``keep`` (the ratio
    to the previous step of the chain; ``level_same`` to ``level_any``)."""
    names = results[0]["levels"]
    lines = [
        "| step | " + " | ".join(names) + " | mean | keep |",
        "|---|" + "---|" * (len(names) + 2),
    ]
    means: dict[str, float] = {}
    prev = None
    for s in STEPS + EXTRA:
        vals = []
        for k in names:
            xs = [r["means"][s][k] for r in results if s in r["means"] and r["means"][s][k] is not None]
            vals.append(float(np.mean(xs)) if xs else None)
        if all(v is None for v in vals):
            continue
        mean = float(np.mean([v for v in vals if v is not None]))
        means[s] = mean
        ref = means.get("level_any") if s == "level_same" else (means.get("ray_ball") if s in EXTRA else prev)
        keep = "" if not ref else f"{mean / ref:.2f}"
        cells = " | ".join("–" if v is None else f"{v:.3f}" for v in vals)
        lines.append(f"| {s} | {cells} | {mean:.3f} | {keep} |")
        if s in STEPS and s != "level_same":
            prev = mean
    return "\n".join(lines)
