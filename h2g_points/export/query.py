"""Questions to an export: which groups hold this splat / point / pixel, and which splats are like it.

    ex = load_export(OUT)                                   # reads OUT/export/features.npz + hierarchy.json
    ex.groups_of_splat(12)                                  # [Group(level=0, name='coarse', id=3, ...), ...]
    ex.groups_at_point([0.1, 0.2, 1.5])                     # same, for the splat nearest to a 3D point
    ex.members_by_feature(z_q, threshold=0.5)               # splats with exp(-|z - z_q|^2) >= 0.5
    ex.members_like_splat(12, threshold=0.5)                # z_q = the feature of splat 12
    hit = pixel_query(OUT, view, (x, y))                    # a pixel of a view: contributors, feature, groups
    ex.members_by_feature(hit.feature, 0.5)

The affinity is the paper's tangent-space score ``exp(-|z - z_q|^2)`` (appendix B.1). A pixel's
feature is the grouping field's ray feature (``GroupingField.ray_tangent`` of its top-K
contributors, as training renders it); its groups per level are voted by the contributors' summed
weights, exactly as ``render-levels`` labels that pixel.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.layout import OutDir


@dataclass(frozen=True)
class Group:
    level: int
    name: str  # level name
    id: int  # node id in hierarchy.json
    size: int  # splats in the node
    eps: float | None  # the epsilon that made the node (None for the root)


@dataclass
class ExportedGroups:
    root: Path
    tangent: np.ndarray  # float32 [N, D]
    labels: np.ndarray  # int32 [N, L]
    leaf: np.ndarray  # int32 [N] deepest node of every splat, -1 unassigned
    xyz: np.ndarray  # float32 [N, 3] (NaN rows for splats left out of the PLY files)
    exported: np.ndarray  # bool [N]
    level_names: list[str]
    nodes: list[dict]
    curvature: float
    variant: str
    manifest: dict | None = None  # OUT/export/manifest.json

    @property
    def num_splats(self) -> int:
        return int(self.labels.shape[0])

    @property
    def num_levels(self) -> int:
        return int(self.labels.shape[1])

    def _index(self, index) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise InputError(f"splat index: expected an integer, got {index!r}")
        if not 0 <= int(index) < self.num_splats:
            raise InputError(f"splat index: expected 0..{self.num_splats - 1}, got {index}")
        return int(index)

    def group(self, level: int, node: int) -> Group | None:
        if node < 0:
            return None
        n = self.nodes[node]
        return Group(level=level, name=self.level_names[level], id=node, size=n["size"], eps=n["eps"])

    def groups_of_splat(self, index: int) -> list[Group | None]:
        """The group holding splat ``index`` at every level (coarse first; None where unassigned)."""
        i = self._index(index)
        return [self.group(k, int(self.labels[i, k])) for k in range(self.num_levels)]

    def nearest_splat(self, point, max_distance: float | None = None) -> int:
        """Index of the exported splat nearest to ``point`` [3] (world)."""
        from scipy.spatial import cKDTree

        p = np.asarray(point, np.float64).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InputError(f"point: expected 3 finite coordinates, got {np.asarray(point).tolist()}")
        if not hasattr(self, "_kdtree"):
            self._kd_index = np.flatnonzero(self.exported)
            self._kdtree = cKDTree(self.xyz[self._kd_index].astype(np.float64))
        dist, j = self._kdtree.query(p, k=1)
        if max_distance is not None and dist > max_distance:
            raise InputError(
                f"point {p.tolist()}: the nearest splat is {dist:.4g} away, more than max_distance={max_distance}"
            )
        return int(self._kd_index[j])

    def groups_at_point(self, point, max_distance: float | None = None) -> list[Group | None]:
        """The groups (per level) of the splat nearest to a 3D ``point``."""
        return self.groups_of_splat(self.nearest_splat(point, max_distance))

    def members(self, node: int, level: int | None = None) -> np.ndarray:
        """Splat indices in node ``node`` (its whole subtree), or those labelled ``node`` at ``level``."""
        if (
            isinstance(node, bool)
            or not isinstance(node, (int, np.integer))
            or not 0 <= node < len(self.nodes)
        ):
            raise InputError(f"node: expected an id 0..{len(self.nodes) - 1}, got {node!r}")
        if level is not None:
            if not 0 <= level < self.num_levels:
                raise InputError(f"level: expected 0..{self.num_levels - 1}, got {level}")
            return np.flatnonzero(self.labels[:, level] == node)
        return np.flatnonzero(self.ancestors(self.leaf, self.nodes[node]["depth"]) == node)

    def ancestors(self, ids: np.ndarray, depth: int) -> np.ndarray:
        """The ancestor at tree depth ``depth`` of every node in ``ids`` (-1 where none: too shallow)."""
        parent = np.array([-1 if n["parent"] is None else n["parent"] for n in self.nodes], np.int64)
        d = np.array([n["depth"] for n in self.nodes], np.int64)
        out = np.asarray(ids, np.int64).copy()
        valid = out >= 0
        while True:
            deeper = valid & (d[np.where(valid, out, 0)] > depth)
            if not deeper.any():
                break
            out[deeper] = parent[out[deeper]]
        return np.where(valid & (d[np.where(valid, out, 0)] == depth), out, -1)

    def affinity(self, z_q) -> np.ndarray:
        """float64 [N]: ``exp(-|z_i - z_q|^2)`` for every splat (0 for splats with non-finite features)."""
        q = np.asarray(z_q, np.float64).reshape(-1)
        if q.shape != (self.tangent.shape[1],) or not np.isfinite(q).all():
            raise InputError(
                f"query feature: expected {self.tangent.shape[1]} finite values, got shape {list(np.shape(z_q))}"
            )
        d2 = ((self.tangent.astype(np.float64) - q) ** 2).sum(axis=1)
        a = np.exp(-d2)
        return np.where(np.isfinite(a), a, 0.0)

    def members_by_feature(self, z_q, threshold: float) -> np.ndarray:
        """Splat indices with ``exp(-|z - z_q|^2) >= threshold``."""
        if not 0.0 <= float(threshold) <= 1.0:
            raise InputError(f"threshold: expected a value in [0, 1], got {threshold}")
        return np.flatnonzero(self.affinity(z_q) >= threshold)

    def members_like_splat(self, index: int, threshold: float) -> np.ndarray:
        i = self._index(index)
        if not np.isfinite(self.tangent[i]).all():
            raise InputError(f"splat index {i}: its feature is not finite; it cannot be a query")
        return self.members_by_feature(self.tangent[i], threshold)


def load_export(out: str | os.PathLike) -> ExportedGroups:
    """Read ``OUT/export/features.npz`` and ``OUT/export/hierarchy.json``, checked against the
    export's manifest (:func:`h2g_points.export.manifest.read_export_manifest`)."""
    from h2g_points.export.manifest import check_content_id, read_export_manifest
    from h2g_points.utils.io import read_npz

    o = OutDir(out)
    manifest = read_export_manifest(o)
    for p in (o.features, o.hierarchy_json):
        if not p.exists():
            raise InputError(f"{p}: missing; run 'h2g-points export WORK --out {o.root}' first")
    try:
        arrays = read_npz(o.features)
    except Exception as exc:
        raise InputError(f"{o.features}: cannot read ({type(exc).__name__}: {exc})") from None
    need = ("tangent", "labels", "leaf", "xyz", "exported", "level_names")
    missing = [k for k in need if k not in arrays]
    if missing:
        raise InputError(f"{o.features}: not an export feature file, missing {', '.join(missing)}")
    try:
        doc = json.loads(o.hierarchy_json.read_text(encoding="utf-8"))
        nodes = doc["nodes"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as exc:
        raise InputError(f"{o.hierarchy_json}: not a hierarchy file ({type(exc).__name__}: {exc})") from None
    cid = arrays.get("content_id")
    check_content_id(o.features, None if cid is None else str(cid), manifest, o)
    check_content_id(o.hierarchy_json, doc.get("content_id"), manifest, o)
    labels = arrays["labels"].astype(np.int32)
    if labels.ndim != 2 or labels.shape[0] != arrays["tangent"].shape[0]:
        raise InputError(
            f"{o.features}: 'labels' {list(labels.shape)} does not match 'tangent' {list(arrays['tangent'].shape)}"
        )
    if labels.size and labels.max() >= len(nodes):
        raise InputError(
            f"{o.features}: labels refer to node {labels.max()}, {o.hierarchy_json} has {len(nodes)}"
        )
    return ExportedGroups(
        root=o.root,
        tangent=arrays["tangent"],
        labels=labels,
        leaf=arrays["leaf"].astype(np.int32),
        xyz=arrays["xyz"],
        exported=arrays["exported"].astype(bool),
        level_names=[str(s) for s in arrays["level_names"]],
        nodes=nodes,
        curvature=float(arrays.get("curvature", 1.0)),
        variant=str(arrays.get("variant", "hyperbolic")),
        manifest=manifest,
    )


@dataclass
class PixelHit:
    pixel: tuple[int, int]  # (x, y): column, row
    ids: np.ndarray  # int64 [K] contributing splats (-1 padding), heaviest first
    weights: np.ndarray  # float [K] their compositing weights
    alpha: float  # rendered alpha at the pixel
    feature: np.ndarray | None  # float32 [D] the ray's tangent feature (None: no contributor)
    groups: list[Group | None]  # per level, as render-levels labels the pixel


def pixel_query(out: str | os.PathLike, view, pixel, *, top_k: int | None = None, cfg=None) -> PixelHit:
    """Render ``view`` (a scene View of the exported scene) and query pixel ``(x, y)``.

    Uses the splats and the grouping field of the work folder that ``OUT/run.json`` names.
    """
    from h2g_points.config import Config
    from h2g_points.export.pixel_labels import render_topk
    from h2g_points.layout import WorkDir
    from h2g_points.splats import Splats

    cfg = cfg or Config()
    from h2g_points.export.manifest import check_export_inputs

    ex = load_export(out)
    _, work = OutDir(out).read_binding()
    check_export_inputs(ex.manifest, WorkDir(work), OutDir(out), features=True)
    splats = Splats.load(WorkDir(work).splats_file)
    if len(splats) != ex.num_splats:
        raise InputError(f"{WorkDir(work).splats_file}: {len(splats)} splats, the export has {ex.num_splats}")
    k = top_k or cfg.export.render_top_k
    ids, weights, alpha = render_topk(splats, view, k)
    return query_rendered_pixel(
        ex, ids, weights, alpha, pixel, work=work, min_alpha=cfg.export.render_min_alpha
    )


def query_rendered_pixel(
    ex: ExportedGroups,
    ids: np.ndarray,
    weights: np.ndarray,
    alpha: np.ndarray,
    pixel,
    *,
    work: str | os.PathLike | None = None,
    min_alpha: float = 0.5,
) -> PixelHit:
    """:func:`pixel_query` on a view already rendered (``ids``/``weights`` [H, W, K], ``alpha`` [H, W]).

    With ``work`` the feature is the grouping field's ray feature; without it, the contributors'
    tangent features averaged with their normalised weights.
    """
    import torch

    from h2g_points.export.pixel_labels import vote_labels

    h, w = np.asarray(alpha).shape
    try:
        x, y = (int(v) for v in pixel)
    except (TypeError, ValueError):
        raise InputError(f"pixel: expected (x, y) integers, got {pixel!r}") from None
    if not (0 <= x < w and 0 <= y < h):
        raise InputError(f"pixel: expected 0 <= x < {w} and 0 <= y < {h}, got ({x}, {y})")
    pid, pw, pa = np.asarray(ids)[y, x], np.asarray(weights)[y, x], float(np.asarray(alpha)[y, x])
    feature = None
    if (pid >= 0).any():
        if work is not None:
            from h2g_points.train.field import GroupingField

            field = GroupingField.load(work)
            t_ids = torch.as_tensor(pid[None], dtype=torch.int64)
            t_w = torch.as_tensor(pw[None], dtype=torch.float32)
            feature = field.ray_tangent(t_ids, t_w)[0].numpy().astype(np.float32)
        else:
            ok = pid >= 0
            wn = pw[ok] / max(float(pw[ok].sum()), 1e-12)
            feature = (wn[:, None] * ex.tangent[pid[ok]].astype(np.float64)).sum(axis=0).astype(np.float32)
    voted = vote_labels(pid[None], pw[None], ex.labels)[0]
    if pa < min_alpha:
        voted[:] = -1
    groups = [ex.group(k, int(voted[k])) for k in range(ex.num_levels)]
    return PixelHit(pixel=(x, y), ids=pid, weights=pw, alpha=pa, feature=feature, groups=groups)
