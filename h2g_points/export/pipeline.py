"""``h2g-points export WORK --out OUT``: trained features -> tree of groups -> per-level files.

Reads ``WORK/colour/splats.npz`` and ``WORK/grouping/features.npz`` and writes, under ``OUT/export/``:

* ``points_levels.ply``: one vertex per exported splat, ``x, y, z`` float32, ``red, green, blue``
  uint8, ``level_0`` (coarsest) .. ``level_{L-1}`` int32 node ids (-1 = unassigned) and
  ``splat_index`` int32 (the splat's row in splats.npz / features.npz);
* ``level_<k>.ply``: the same vertices coloured by their group at level k (a colour per node);
* ``hierarchy.json``: every node (``id``, ``parent``, ``children``, ``depth``, ``level``, ``size``,
  ``eps``, ``counts`` per level), the level names and the cut rule;
* ``features.npz``: ``tangent`` float32 [N, D], ``labels`` int32 [N, L], ``leaf`` int32 [N] (the
  deepest node of every splat, -1 unassigned), ``xyz`` float32 [N, 3],
  ``exported`` bool [N] (row is in the PLY files), ``clustered`` bool [N], ``curvature``, ``variant``,
  ``level_names``: everything :mod:`h2g_points.export.query` needs;
* ``config.yaml``: the resolved config;
* ``manifest.json``: the files of the export, its level count and content id
  (:mod:`h2g_points.export.manifest`); the whole folder is written beside ``OUT/export`` and swapped
  in at the end, so that a killed or failed export leaves the previous one whole.

A splat with a non-finite position or colour is dropped from the PLY files alone; a splat with a
non-finite feature stays in them with label -1 at every level.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.export.hierarchy import GroupTree, build_hierarchy, first_levels
from h2g_points.export.levels import labels_from_cuts, together_cuts, together_scores
from h2g_points.export.linkage import linkage_tree
from h2g_points.export.manifest import (
    ExportStage,
    check_features_splats,
    content_id,
    export_fingerprint,
    npz_digest,
)
from h2g_points.export.ply import write_points_ply
from h2g_points.export.propagate import propagate_groups
from h2g_points.layout import OutDir, WorkDir
from h2g_points.utils.log import note
from h2g_points.utils.palette import group_colors

LEVEL_RULES = {
    "eps": (
        "eps: a splat's label at level k is the deepest node of its branch made at an epsilon >= "
        "level_bands[k].eps_min; the bands cut the epsilons at which the tree split at their largest "
        "jumps in scale (log eps), or are export.level_eps"
    ),
    "depth": (
        "depth: level k holds the nodes at tree depth k+1 (the root, every clustered splat, is depth 0); "
        "a splat whose branch of the tree ends above depth k+1 keeps its deepest node at level k"
    ),
}
LEVEL_RULES["supervision"] = (
    "supervision: top-down from level k-1's cut, a group stays whole at level k of L when the training "
    "views' 2D forests hold its children's pixels together (lowest common ancestor at relative depth "
    ">= k/(L-1): level 0 the same tree, level L-1 the same leaf) for at least export.level_together "
    "of the pixel pairs across two children (export.level_scope 'children'), across two children of it "
    "or of any group below it ('subtree'), or both ('both'); h2g_points.export.levels"
)
LABEL_MAP_RULE = "render label maps (uint16 PNG): value = node id + 1, 0 = none"


@dataclass
class Features:
    tangent: np.ndarray  # float32 [N, D]
    curvature: float
    variant: str
    lifted: np.ndarray | None = None  # float32 [N, D], features read back from the supervised rays
    weight: np.ndarray | None = None  # float32 [N], supervised weight (rays' worth)
    pairs: dict | None = None  # (view, splat, leaf, weight) of the supervision seen through the splats
    pair_views: list[str] | None = None


@dataclass
class ExportResult:
    out: OutDir
    tree: GroupTree
    labels: np.ndarray  # int32 [N, L]
    names: list[str]
    exported: np.ndarray  # bool [N]
    seconds: dict


def load_features(path: str | os.PathLike, n: int | None = None) -> Features:
    """Read ``features.npz`` (``tangent`` [N, D]; ``curvature`` and ``variant`` if present)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such features file; run 'h2g-points train' first")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "tangent" not in data.files:
                raise InputError(f"{path}: expected an array 'tangent' [N, D], found {sorted(data.files)}")
            tangent = np.asarray(data["tangent"])
            curvature = float(data["curvature"]) if "curvature" in data.files else 1.0
            variant = str(data["variant"]) if "variant" in data.files else "hyperbolic"
            lifted = weight = pairs = pair_views = None
            if "lifted" in data.files and "supervised_weight" in data.files:
                lifted = np.asarray(data["lifted"], np.float32)
                weight = np.asarray(data["supervised_weight"], np.float32)
            if "pair_view" in data.files:
                pairs = {k: np.asarray(data[f"pair_{k}"]) for k in ("view", "splat", "leaf", "weight")}
                pair_views = [str(v) for v in data["pair_views"]]
    except InputError:
        raise
    except Exception as exc:  # a damaged or non-npz file
        raise InputError(f"{path}: cannot read features ({type(exc).__name__}: {exc})") from None
    if tangent.ndim != 2 or tangent.shape[1] == 0 or not np.issubdtype(tangent.dtype, np.floating):
        raise InputError(
            f"{path}: 'tangent' must be a float [N, D] array, got {tangent.dtype} {list(tangent.shape)}"
        )
    if n is not None and tangent.shape[0] != n:
        raise InputError(f"{path}: 'tangent' has {tangent.shape[0]} rows, expected one per splat ({n})")
    for name, arr, shape in (
        ("lifted", lifted, tangent.shape),
        ("supervised_weight", weight, tangent.shape[:1]),
    ):
        if arr is not None and arr.shape != shape:
            raise InputError(f"{path}: '{name}' has shape {list(arr.shape)}, expected {list(shape)}")
    if pairs is not None and (
        len({a.shape for a in pairs.values()}) != 1
        or (pairs["splat"].size and (pairs["splat"].min() < 0 or pairs["splat"].max() >= tangent.shape[0]))
        or (pairs["view"].size and pairs["view"].max() >= len(pair_views))
    ):
        raise InputError(f"{path}: the 'pair_*' arrays do not agree with each other or with 'tangent'")
    return Features(
        tangent=tangent.astype(np.float32, copy=False),
        curvature=curvature,
        variant=variant,
        lifted=lifted,
        weight=weight,
        pairs=pairs,
        pair_views=pair_views,
    )


def hierarchy_document(
    tree: GroupTree, labels: np.ndarray, names: list[str], rule: str = "eps", bands=None, **extra
) -> dict:
    """The content of hierarchy.json."""
    levels = labels.shape[1]
    counts = np.zeros((tree.num_nodes, levels), np.int64)
    for k in range(levels):
        ids, c = np.unique(labels[:, k], return_counts=True)
        keep = ids >= 0
        counts[ids[keep], k] = c[keep]
    first = first_levels(labels, tree.num_nodes)
    nodes = []
    for i in range(tree.num_nodes):
        nodes.append(
            {
                "id": i,
                "parent": None if tree.parent[i] < 0 else int(tree.parent[i]),
                "children": [int(c) for c in tree.children[i]],
                "depth": int(tree.depth[i]),
                "level": None if first[i] < 0 else int(first[i]),
                "size": int(tree.size[i]),
                "eps": None if not np.isfinite(tree.eps[i]) else float(tree.eps[i]),
                "counts": [int(c) for c in counts[i]],
            }
        )
    return {
        "format": "h2g_points hierarchy 1",
        "levels": list(names),
        "level_rule": LEVEL_RULES[rule],
        "level_bands": None
        if bands is None
        else [
            {
                "level": k,
                "eps_max": None if not np.isfinite(hi) else hi,
                "eps_min": None if not np.isfinite(lo) else lo,
            }
            for k, (hi, lo) in enumerate(bands)
        ],
        "label_maps": LABEL_MAP_RULE,
        "num_nodes": tree.num_nodes,
        "max_depth": tree.max_depth,
        "capped": bool(tree.capped),
        **extra,
        "nodes": nodes,
    }


def _forests(work: WorkDir, stems: list[str] | None) -> dict | None:
    """view index -> (parents, n_leaves) of the supervision files the pairs were recorded from."""
    from h2g_points.supervision import load_supervision

    if not stems:
        return None
    out = {}
    for i, stem in enumerate(stems):
        path = work.supervision_file(stem)
        if not path.exists():
            return None
        sup = load_supervision(path)
        out[i] = (np.asarray(sup.parents, np.int64), int(sup.n_leaves))
    return out


def _colors_uint8(colors: np.ndarray) -> np.ndarray:
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def export_work(work: str | os.PathLike, out: str | os.PathLike, cfg=None) -> ExportResult:
    """Cluster the work folder's per-splat features and write ``OUT/export/`` (see module doc).

    The files are written into a staging folder beside ``OUT/export`` and swapped in at the end with
    their manifest (:mod:`h2g_points.export.manifest`): a failed or killed export leaves the previous
    export whole. The output folder is checked for writing before the clustering starts.
    """
    from h2g_points.utils.io import check_writable

    root = check_writable(OutDir(out).root)
    existed = root.exists()
    stages: list[ExportStage] = []
    try:
        return _export_work(work, out, cfg, stages)
    finally:
        for st in stages:
            st.discard()
        if not existed and root.is_dir() and not any(root.iterdir()):
            root.rmdir()  # a failed first export leaves no empty OUT behind


def _export_work(work, out, cfg, stages: list) -> ExportResult:
    from h2g_points.config import Config, apply_num_threads, save_config, to_dict
    from h2g_points.splats import Splats
    from h2g_points.utils.io import atomic_savez, atomic_write_json

    cfg = cfg or Config()
    apply_num_threads(cfg)
    ecfg = cfg.export
    ecfg.validate()
    w, o = WorkDir(work), OutDir(out)
    scene_dir = w.scene_dir()
    t0 = time.perf_counter()
    splats = Splats.load(w.splats_file)
    n = len(splats)
    if n == 0:
        raise InputError(f"{w.splats_file}: the splat file holds no splats")
    check_features_splats(w.features_file, w.splats_file, splats)
    feats = load_features(w.features_file, n)
    means = splats.means.numpy().astype(np.float32)
    colors = splats.colors.numpy()
    exported = np.isfinite(means).all(axis=1) & np.isfinite(colors).all(axis=1)
    if not exported.any():
        raise InputError(f"{w.splats_file}: no splat has a finite position and colour")
    tangent = feats.tangent
    if ecfg.features == "lifted":
        if feats.lifted is not None:
            tangent = feats.lifted
        else:
            note(
                f"export: {w.features_file} has no lifted features (trained by an older version): "
                "clustering the per-splat table instead; retrain the grouping stage for lifted features"
            )
    finite = exported & np.isfinite(tangent).all(axis=1)
    weight = feats.weight if feats.weight is not None else np.full(n, np.inf, np.float32)
    clustered = finite & (weight >= ecfg.min_weight)
    if not clustered.any():
        raise InputError(
            f"{w.features_file}: no splat has a supervised weight >= export.min_weight = {ecfg.min_weight}"
        )
    t1 = time.perf_counter()

    if ecfg.tree == "linkage":
        tree = linkage_tree(tangent, ecfg, valid=clustered, seed=cfg.seed)
    else:
        tree = build_hierarchy(tangent, ecfg, valid=clustered, seed=cfg.seed)
    names = ecfg.names
    rule = ecfg.level_rule
    cuts = None
    if rule == "supervision":
        forests = _forests(w, feats.pair_views) if feats.pairs is not None else None
        if forests:
            scores = together_scores(tree, feats.pairs, forests, ecfg.levels, ecfg.level_scope)
            cuts = together_cuts(tree, scores, ecfg.level_together)
        else:
            note(
                f"export: {w.features_file} holds no supervision pairs (or WORK/supervision is gone): "
                "named levels by the rule 'eps' instead of 'supervision'"
            )
            rule = "eps"
    leaf, propagated = propagate_groups(means, tree.leaf, finite & ~clustered)
    tree.leaf = leaf
    tree.recount()
    if cuts is not None:
        labels = labels_from_cuts(tree, cuts)
    else:
        labels = tree.level_labels(ecfg.levels, rule, ecfg.level_eps)
    bands = tree.level_bands(ecfg.levels, ecfg.level_eps) if rule == "eps" else None
    t2 = time.perf_counter()
    cid = content_id(labels, tree.leaf, tree.parent, names)
    st = ExportStage(o)  # OUT/.export.new-<pid>.tmp: the files go there, then it replaces OUT/export
    stages.append(st)

    xyz = means[exported]
    rgb = _colors_uint8(colors[exported])
    lab = labels[exported]
    index = np.flatnonzero(exported).astype(np.int32)
    extra = {
        "supervised_weight": np.where(np.isfinite(weight), weight, -1.0).astype(np.float32)[exported],
        "propagated": propagated[exported].astype(np.uint8),
    }
    comments = [
        f"h2g_points export; levels {', '.join(names)} (level_0 coarsest); -1 = unassigned; "
        "propagated = 1: labels taken from clustered neighbours (no supervised ray saw the splat)",
        f"content_id {cid}",
    ]
    props = {f"level_{k}": lab[:, k].astype(np.int32) for k in range(ecfg.levels)}
    props["splat_index"] = index
    props.update(extra)
    write_points_ply(st.points_levels, xyz, rgb, props, comments=comments)
    for k in range(ecfg.levels):
        write_points_ply(
            st.level_ply(k),
            xyz,
            group_colors(lab[:, k]),
            {f"level_{k}": lab[:, k].astype(np.int32), "splat_index": index, **extra},
            comments=[
                f"h2g_points export; level {k} ({names[k]}) coloured by group; -1 = unassigned",
                f"content_id {cid}",
            ],
        )
    atomic_savez(  # uncompressed: [N, D] float features shrink by 8% in 1 s (tumbler)
        st.features,
        compressed=False,
        tangent=tangent,
        labels=labels,
        leaf=tree.leaf,
        xyz=np.where(exported[:, None], means, np.float32(np.nan)).astype(np.float32),
        exported=exported,
        clustered=clustered,
        propagated=propagated,
        supervised_weight=weight.astype(np.float32),
        curvature=np.float32(feats.curvature),
        variant=np.array(feats.variant),
        level_names=np.array(names),
        content_id=np.array(cid),
    )
    t3 = time.perf_counter()
    seconds = {"load": t1 - t0, "hierarchy": t2 - t1, "write": t3 - t2}
    doc = hierarchy_document(
        tree,
        labels,
        names,
        rule,
        bands,
        num_splats=n,
        num_exported=int(exported.sum()),
        num_clustered=int(clustered.sum()),
        num_propagated=int(propagated.sum()),
        tree_builder=ecfg.tree,
        features=ecfg.features if feats.lifted is not None else "table",
        hdbscan_fits=tree.n_hdbscan,
        settings=to_dict(ecfg),
        seed=cfg.seed,
        seconds={k: round(v, 3) for k, v in seconds.items()},
        content_id=cid,
    )
    atomic_write_json(st.hierarchy_json, doc)
    save_config(cfg, st.export_dir / "config.yaml")
    inputs = {"splats": splats.digest(), "features": npz_digest(w.features_file)}
    fingerprint = export_fingerprint(w, cfg, inputs).to_dict()
    manifest = {"content_id": cid, "levels": int(ecfg.levels), "level_names": list(names), "num_splats": n}
    st.commit({**manifest, **inputs, "fingerprint": fingerprint}, scene_dir, w.root)
    return ExportResult(out=o, tree=tree, labels=labels, names=names, exported=exported, seconds=seconds)
