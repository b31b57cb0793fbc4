"""``evaluate(out, gt, cfg)``: every protocol that the ground truth supports, on an output folder.

Ground truth is either

- a synthetic scene's ``gt/`` folder (or the scene folder holding it): 3D Completeness on query sets
  drawn from the GT points (:func:`h2g_points.eval.synthetic.build_queries`), group recall on the
  evaluated views against every GT node visible in them, and the 3D point metrics of the export; or
- a GARField annotation folder (one query set, or a folder of them; see
  :mod:`h2g_points.eval.garfield`): 3D Completeness on its queries and group recall on its views
  against all of their annotated masks.

Tangent feature maps are rendered once per evaluated view by ``render_fn(camera) -> [H, W, D]``;
by default ``h2g_points.train.field.GroupingField.load(work).render_tangent(camera, splats)`` with
the work folder named by ``OUT/run.json``. Results go to ``OUT/metrics.json`` and ``OUT/metrics.md``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.eval.completeness import (
    affinity_map,
    completeness,
    mean_completeness,
    threshold_grid,
)
from h2g_points.eval.recall import RecallResult, group_recall, pool_recall, view_candidates
from h2g_points.layout import OutDir, WorkDir
from h2g_points.utils.progress import progress

RenderFn = Callable[[object], np.ndarray]


def default_renderer(work_dir: str | os.PathLike, top_k: int = 8, compact: bool = False) -> RenderFn:
    """Tangent maps through the trained grouping field of ``work_dir`` (the training stage's API:
    ``GroupingField.load(work).render_tangent(camera, splats, top_k)`` -> (tangent, alpha)).

    compact: the maps in the isometric d + 1 coordinates of the field's linear head
    (:meth:`~h2g_points.train.field.GroupingField.compact_head`; ``eval.feature_span``): every
    distance between pixels kept to float32 rounding, which is all that 3D Completeness and group
    recall read, at (d + 1) / D of the bytes and of the work after rendering."""
    try:
        from h2g_points.train.field import GroupingField
    except ImportError as exc:  # until the training stage provides it
        raise RuntimeError(
            f"evaluation needs h2g_points.train.field.GroupingField to render tangent maps ({exc})"
        ) from exc
    import torch

    from h2g_points.splats import Splats

    work = WorkDir(work_dir)
    if not work.splats_file.exists():
        raise InputError(f"{work.splats_file}: file not found (run 'h2g-points train' first)")
    field = GroupingField.load(work.root)
    splats = Splats.load(work.splats_file)

    def render(camera) -> np.ndarray:
        with torch.no_grad():
            t = field.render_tangent(camera, splats, top_k=top_k, compact=compact)
        if isinstance(t, tuple):  # (tangent [H, W, D], alpha [H, W])
            t = t[0]
        return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)

    return render


def _render(render_fn: RenderFn, cam) -> np.ndarray:
    t = np.asarray(render_fn(cam))
    if t.ndim != 3 or t.shape[:2] != (cam.height, cam.width):
        raise ValueError(
            f"render_fn({cam.name}): expected a tangent map [{cam.height}, {cam.width}, D], got {list(t.shape)}"
        )
    return t


def _workers(cfg) -> int:
    """Threads for the group-recall candidates: ``num_threads``, or every core this process may use."""
    n = int(getattr(cfg, "num_threads", 0) or 0)
    if n > 0:
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def _candidates(tangent: np.ndarray, ec, seed: int, workers: int = 1) -> list[np.ndarray]:
    return view_candidates(
        tangent,
        ec.eps_schedule,
        min_size=ec.min_size,
        max_nodes=ec.max_candidates,
        max_points=ec.max_cluster_points,
        seed=seed,
        workers=workers,
        span=ec.feature_span,
    )


class _RecallViews:
    """Group recall of the evaluated views, in the order they are added.

    With several workers and several views, each view goes to a worker process as a whole (its
    candidates and scores run there on one thread) while this process renders the next views; at most
    ``workers`` views wait in the queue, so that few tangent maps are held at once. With one view the
    workers build the HDBSCAN trees of that view instead (``recursive_hdbscan(workers=...)``).
    The results do not depend on where they are computed.
    """

    def __init__(self, ec, workers: int, views: int):
        self.ec = ec
        self.workers = max(1, int(workers))
        self.per_view = self.workers > 1 and views > 1
        self._items: list = []

    def add(self, tangent: np.ndarray, gt_masks: list[np.ndarray], seed: int) -> None:
        if not self.per_view:
            self._items.append(_recall(tangent, gt_masks, self.ec, seed, self.workers))
            return
        from concurrent.futures import FIRST_COMPLETED, wait

        from h2g_points.eval.recall import span_coordinates, worker_pool

        ec = self.ec
        if ec.feature_span:  # the span coordinates the worker would compute (the same bits), a quarter
            h, w, d = tangent.shape  # of the bytes to send; the worker then clusters them as given
            tangent = span_coordinates(tangent.reshape(-1, d)).reshape(h, w, -1)
            ec = dataclasses.replace(ec, feature_span=False)
        busy = [f for f in self._items if not f.done()]
        while len(busy) >= 2 * self.workers:
            wait(busy, return_when=FIRST_COMPLETED)
            busy = [f for f in busy if not f.done()]
        self._items.append(worker_pool(self.workers).submit(_recall, tangent, gt_masks, ec, seed, 1))

    def __len__(self) -> int:
        return len(self._items)

    def results(self) -> list[RecallResult]:
        return [r.result() if not isinstance(r, RecallResult) else r for r in self._items]


def _recall(tangent: np.ndarray, gt_masks: list[np.ndarray], ec, seed: int, workers: int = 1) -> RecallResult:
    groups = [m for m in gt_masks if int(np.count_nonzero(m)) >= ec.min_gt_pixels]
    cands = _candidates(tangent, ec, seed, workers)
    return group_recall(
        cands,
        groups,
        ec.budgets,
        ec.budget_seeds,
        base_seed=ec.base_seed,
        n_pixels=tangent.shape[0] * tangent.shape[1],
    )


def _resolve_gt(gt: str | os.PathLike) -> tuple[str, Path]:
    from h2g_points.eval.garfield import find_query_folders
    from h2g_points.eval.synthetic import is_synthetic_gt

    gt = Path(gt)
    if not gt.exists():
        raise InputError(f"--gt {gt}: no such folder")
    if is_synthetic_gt(gt):
        return "synthetic", gt
    if is_synthetic_gt(gt / "gt"):
        return "synthetic", gt / "gt"
    if find_query_folders(gt):
        return "garfield", gt
    raise InputError(
        f"--gt {gt}: expected a synthetic scene's gt/ folder (hierarchy.json) or a GARField annotation folder "
        "(camera_path.json, groundtruth.json, experiment_info.json)"
    )


def evaluate(
    out: str | os.PathLike,
    gt: str | os.PathLike,
    cfg=None,
    transform: str | os.PathLike | np.ndarray | None = None,
    *,
    render_fn: RenderFn | None = None,
) -> dict:
    """Evaluate the output folder ``out`` against ``gt``; writes OUT/metrics.json and OUT/metrics.md.

    transform: GARField layout only: a JSON file (or a 4x4 array) ``colmap_from_garfield``.
    render_fn: camera -> tangent map [H, W, D]; default :func:`default_renderer` of OUT's work folder.
    Returns the metrics dict that metrics.json holds.
    """
    from h2g_points.config import Config, apply_num_threads, to_dict
    from h2g_points.utils.io import atomic_write_json, atomic_write_text

    cfg = cfg if cfg is not None else Config()
    apply_num_threads(cfg)
    ec = cfg.eval
    out_dir = OutDir(out)
    if not out_dir.root.is_dir():
        raise InputError(f"OUT {out_dir.root}: no such folder")
    layout, gt_dir = _resolve_gt(gt)
    # the ground truth first (cheap, and what is wrong most often), then the output and its work
    sets = _read_garfield(gt_dir, transform) if layout == "garfield" else None
    if layout == "synthetic" and out_dir.run_json.exists():
        check_gt_scene(gt_dir, out_dir.read_binding()[0], cfg.scene)
    if render_fn is None:
        _, work = out_dir.read_binding()
        if layout == "synthetic":  # the export's points are scored with the work folder's features
            check_export_of_work(out_dir, WorkDir(work))
        else:
            check_garfield_scene(sets, work)
        render_fn = default_renderer(work, top_k=cfg.grouping.top_k, compact=ec.feature_span)
    from h2g_points.utils.io import check_writable, remove_stale_tmp

    check_writable(out_dir.root)
    remove_stale_tmp(out_dir.root)  # metrics files of killed runs
    t0 = time.perf_counter()
    workers = _workers(cfg)
    if layout == "synthetic":
        metrics = _evaluate_synthetic(out_dir, gt_dir, ec, render_fn, cfg.seed, cfg.scene, workers)
    else:
        metrics = _evaluate_garfield(sets, ec, render_fn, workers)
    metrics = {
        "out": str(out_dir.root.resolve()),
        "gt": str(gt_dir.resolve()),
        "layout": layout,
        **metrics,
        "seconds": round(time.perf_counter() - t0, 2),
        "config": to_dict(ec),
    }
    atomic_write_json(out_dir.metrics_json, metrics)
    atomic_write_text(out_dir.metrics_md, metrics_markdown(metrics))
    return metrics


def check_export_of_work(out: OutDir, work: WorkDir) -> None:
    """The export must be whole, and made from the splats and features of the work folder (the
    field that renders the feature maps)."""
    from h2g_points.export.manifest import (
        check_content_id,
        check_export_inputs,
        ply_content_id,
        read_export_manifest,
    )

    manifest = read_export_manifest(out)
    check_content_id(out.points_levels, ply_content_id(out.points_levels), manifest, out)
    check_export_inputs(manifest, work, out, features=True)


def _scene_views(scene_dir: Path, scene_cfg) -> dict:
    import dataclasses

    from h2g_points.scene import load_scene

    scene = load_scene(scene_dir, dataclasses.replace(scene_cfg, max_side=0, downscale=1.0))
    return {v.name: v for v in scene.views}


def check_gt_scene(gt_dir: Path, out_scene: Path, scene_cfg) -> None:
    """A synthetic ground truth must be of the scene the output was made from: the same view names,
    sizes and camera poses (a copy of the scene elsewhere is fine); else one line saying what differs."""
    gt_scene = gt_dir.parent
    if gt_scene.resolve() == Path(out_scene).resolve() or not Path(out_scene).is_dir():
        return  # the same folder, or the output's scene is gone: nothing to compare with
    ours = _scene_views(Path(out_scene), scene_cfg)
    theirs = _scene_views(gt_scene, scene_cfg)
    head = f"--gt {gt_dir}: the ground truth is of scene {gt_scene}, the output of scene {out_scene}"
    only = sorted(set(theirs) - set(ours))
    if only:
        raise InputError(
            f"{head}; views {', '.join(only[:3])}{' ...' if len(only) > 3 else ''} are not in the latter"
        )
    for name, v in theirs.items():
        w = ours[name]
        if (v.width, v.height) != (w.width, w.height):
            raise InputError(f"{head}; view {name} is {v.width}x{v.height} there, {w.width}x{w.height} here")
        scale = max(1.0, float(np.abs(w.cam_from_world[:3, 3]).max()))
        if not np.allclose(v.cam_from_world, w.cam_from_world, atol=1e-5 * scale):
            raise InputError(f"{head}; view {name} has another camera pose there")


def check_garfield_scene(sets, work: str | os.PathLike, min_share: float = 0.01) -> None:
    """Every GARField query set must look at the splats of the work folder: some camera of it has at
    least ``min_share`` of the splat centres in front of it and inside its picture."""
    from h2g_points.eval.garfield import CAMERA_PATH, project
    from h2g_points.splats import Splats

    xyz = Splats.load(WorkDir(work).splats_file).means.numpy().astype(np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if not len(xyz):
        return
    for qs in sets:
        best = 0.0
        for cam in qs.cameras:
            uv, z = project(xyz, cam.K, cam.cam_from_world)
            inside = (
                (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            )
            best = max(best, float(inside.mean()))
        if best < min_share:
            raise InputError(
                f"--gt {qs.root}: no camera of {CAMERA_PATH} sees the splats of {work} (at most {100 * best:.2f}% "
                "of them in view): the ground truth is of another scene, or the transform is wrong"
            )


def _read_garfield(gt_dir: Path, transform) -> list:
    from h2g_points.eval.garfield import read_query_sets, read_transform

    t = None
    if transform is not None:
        t = (
            np.asarray(transform, dtype=np.float64)
            if isinstance(transform, np.ndarray)
            else read_transform(transform)
        )
        if t.shape != (4, 4):
            raise InputError(f"transform: expected a 4x4 matrix, got shape {list(t.shape)}")
    return read_query_sets(gt_dir, t)


def _evaluate_garfield(sets: list, ec, render_fn: RenderFn, workers: int = 1) -> dict:
    thresholds = threshold_grid(ec.thresholds, ec.max_threshold)
    per_query, results = [], []
    n_recall = sum(1 for q in sets for m in q.all_masks if m)
    if ec.max_recall_views > 0:
        n_recall = min(n_recall, ec.max_recall_views)
    recalls = _RecallViews(ec, workers, n_recall)
    total = sum(len(q.cameras) for q in sets)
    bar = progress(total=total, desc="eval views")
    for qi, qs in enumerate(sets):
        maps = []
        for vi, cam in enumerate(qs.cameras):
            tangent = _render(render_fn, cam)
            maps.append(affinity_map(tangent, qs.clicks[vi]))
            if qs.all_masks[vi] and (ec.max_recall_views <= 0 or len(recalls) < ec.max_recall_views):
                recalls.add(tangent, qs.all_masks[vi], seed=ec.base_seed + 1000 * qi + vi)
            del tangent
            bar.update(1)
        res = completeness(maps, qs.masks, thresholds)
        results.append(res)
        per_query.append({"folder": str(qs.root), **res.to_dict()})
    bar.close()
    comp = mean_completeness(results)
    comp["per_query"] = per_query
    return {
        "completeness": comp,
        "group_recall": pool_recall(recalls.results()).summary(ec.auc_budgets) if len(recalls) else None,
        "points": None,
    }


def _evaluate_synthetic(
    out_dir: OutDir, gt_dir: Path, ec, render_fn: RenderFn, seed: int, scene_cfg, workers: int = 1
) -> dict:
    import dataclasses

    from h2g_points.eval.points import point_metrics, read_point_labels, read_points_levels
    from h2g_points.eval.synthetic import (
        build_queries,
        read_hierarchy,
        scene_eval_views,
        view_groups,
        view_label_maps,
    )
    from h2g_points.scene import load_scene

    scene_dir = gt_dir.parent
    hier = read_hierarchy(gt_dir)
    names = [str(n) for n in hier["levels"]]
    # the training's split (holdout_every), at the ground truth's native size (no resizing)
    scene = load_scene(scene_dir, dataclasses.replace(scene_cfg, max_side=0, downscale=1.0))
    views = scene_eval_views(scene, ec.views)
    if not views:
        raise InputError(f"{scene_dir}: the scene has no views to evaluate")
    recall_count = len(views)  # group recall runs on the evaluated views
    query_views, queries_from = views, ec.views
    if len(views) < ec.query_views:  # too few held-out views for a query set: draw them from all views
        query_views, queries_from = list(scene.views), "all"
    views = list(views) + [v for v in query_views if all(v is not w for w in views)]
    label_cache: dict[int, np.ndarray] = {}

    def labels_of(i: int) -> np.ndarray:
        if i not in label_cache:
            v = views[i]
            label_cache[i] = view_label_maps(gt_dir, v.stem, len(names), (v.height, v.width))
        return label_cache[i]

    pl_path = gt_dir / "point_labels.npz"
    gt_xyz = gt_labels = None
    if pl_path.exists():
        gt_xyz, gt_labels = read_point_labels(pl_path)
        if gt_labels.shape[1] != len(names):
            raise InputError(
                f"{pl_path}: labels has {gt_labels.shape[1]} levels, hierarchy.json {len(names)}"
            )
    queries = []
    if gt_xyz is not None and ec.queries > 0:
        q_index = [next(i for i, w in enumerate(views) if w is v) for v in query_views]
        queries = build_queries(
            query_views,
            lambda i: labels_of(q_index[i]),
            gt_xyz,
            gt_labels,
            n_queries=ec.queries,
            n_views=ec.query_views,
            seed=seed,
        )
        for q in queries:  # indices into views
            q.views = [q_index[v] for v in q.views]
    recall_views = list(range(recall_count))
    if ec.max_recall_views > 0:
        recall_views = recall_views[: ec.max_recall_views]
    needed = sorted(set(recall_views) | {v for q in queries for v in q.views})
    thresholds = threshold_grid(ec.thresholds, ec.max_threshold)
    score_maps: dict[tuple[int, int], np.ndarray] = {}
    recalls = _RecallViews(ec, workers, len(recall_views))
    for vi in progress(needed, desc="eval views"):
        cam = views[vi]
        tangent = _render(render_fn, cam)
        for qi, q in enumerate(queries):
            if vi in q.views:
                score_maps[(qi, vi)] = affinity_map(tangent, q.clicks[q.views.index(vi)])
        if vi in recall_views:
            groups = [m for _, _, m in view_groups(labels_of(vi), ec.min_gt_pixels)]
            if groups:
                recalls.add(tangent, groups, seed=ec.base_seed + vi)
        del tangent
    results, per_query = [], []
    for qi, q in enumerate(queries):
        maps = [score_maps[(qi, v)] for v in q.views]
        res = completeness(maps, {names[k]: m for k, m in q.masks.items()}, thresholds)
        results.append(res)
        per_query.append(
            {"point": q.point, "views": [views[v].name for v in q.views], "clicks": q.clicks, **res.to_dict()}
        )
    comp = mean_completeness(results)
    comp["per_query"] = per_query

    points = None
    if gt_xyz is not None:
        xyz, lab = read_points_levels(out_dir.points_levels)
        points = point_metrics(
            xyz, lab, gt_xyz, gt_labels, max_distance=ec.point_match_distance, level_names=names
        )
        for entry in points["levels"].values():
            entry.pop("best_any", None)  # per-node detail stays out of metrics.json
    return {
        "views": [v.name for v in views[:recall_count]],
        "query_views_from": queries_from,
        "completeness": comp,
        "group_recall": pool_recall(recalls.results()).summary(ec.auc_budgets) if len(recalls) else None,
        "points": points,
    }


def _f(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def metrics_markdown(m: dict) -> str:
    """The short Markdown tables of metrics.json."""
    lines = [f"# Evaluation ({m['layout']} ground truth)", "", f"GT: `{m['gt']}`", ""]
    comp = m.get("completeness") or {}
    if comp.get("levels"):
        lines += [
            f"## 3D Completeness ({comp['queries']} query set(s))",
            "",
            "| level | view-wise | level-wise | CTR |",
            "|---|---|---|---|",
        ]
        for name, v in comp["levels"].items():
            lines.append(f"| {name} | {_f(v['view_wise'])} | {_f(v['level_wise'])} | {_f(v['ctr'])} |")
        lines.append(
            f"| **mean** | {_f(comp['view_wise_mean'])} | {_f(comp['level_wise_mean'])} | {_f(comp['ctr_mean'])} |"
        )
        lines.append("")
    rec = m.get("group_recall")
    if rec and rec.get("native"):
        lines += [
            f"## Group recall ({rec['groups']} GT groups in {rec['views']} view(s), "
            f"{rec['candidates_per_view']:.1f} candidates per view)",
            "",
            "| budget | mIoU | R@0.50 | R@0.75 |",
            "|---|---|---|---|",
        ]
        nat = rec["native"]
        lines.append(f"| native | {_f(nat['miou'])} | {_f(nat['r@0.50'])} | {_f(nat['r@0.75'])} |")
        for k, v in rec["budgets"].items():
            lines.append(f"| K={k} | {_f(v['miou'])} | {_f(v['r@0.50'])} | {_f(v['r@0.75'])} |")
        for k, v in rec["auc"].items():
            lines.append(f"| AUC_{k} | {_f(v['miou'])} | {_f(v['r@0.50'])} | {_f(v['r@0.75'])} |")
        lines.append("")
    pts = m.get("points")
    if pts:
        lines += [
            f"## 3D point metrics ({pts['splats_matched']} of {pts['splats']} splats matched within "
            f"{pts['match_distance']:.4g})",
            "",
            "| GT level | GT groups | unmatched | mIoU (any exported level) | mIoU (same level) |",
            "|---|---|---|---|---|",
        ]
        for name, v in pts["levels"].items():
            lines.append(
                f"| {name} | {v['groups']} | {v['unmatched']} | {_f(v['miou_any'])} | {_f(v.get('miou_same_level'))} |"
            )
        lines.append(f"| **mean** | | | {_f(pts['miou_any'])} | {_f(pts['miou_same_level'])} |")
        lines.append("")
        lines.append(
            "Exported groups per level: " + ", ".join(f"{k}: {v}" for k, v in pts["exported_groups"].items())
        )
        lines.append("")
    lines.append(f"Evaluated in {m.get('seconds', 0):.1f} s.")
    return "\n".join(lines) + "\n"
