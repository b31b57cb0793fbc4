"""Per-image 2D hierarchy supervision and its cache in the work folder (paper Sec. 3.1).

For one image: proposals (:mod:`.proposals`) -> leaves and the proposal containment forest
(:mod:`.leaves`) -> leaf descriptors (:mod:`.descriptors`) -> one tree per root group
(:func:`build_forest`) -> ``WORK/supervision/<stem>.npz``:

    leaf_labels int32 [H, W]   view size; -1 unlabeled; leaves 0..L-1
    parents     int32 [L + I]  leaves first, then internal nodes; -1 at roots
    roots       int32 [L]      root node of every leaf
    depths      int32 [L + I]  root = 0
    heights     float32 [L + I]
    settings    JSON text of the settings that made the file; settings_hash their hash

A file is reused when its ``settings_hash`` matches (config section ``supervision`` without
``workers``/``preview``, the view's name and size, the image file's size and time, the precomputed
masks' / features' files, the code version); otherwise it is recomputed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from h2g_points.errors import InputError
from h2g_points.supervision.descriptors import affinity, l2_normalize, leaf_descriptors
from h2g_points.supervision.leaves import LeafSet, ProposalSet, build_leaves
from h2g_points.supervision.proposals import (
    check_folder_names,
    folder_entry,
    image_proposals,
    oracle_folder,
)
from h2g_points.supervision.tree import node_depths, node_roots, spectral_tree
from h2g_points.utils.io import atomic_savez, atomic_write_image, settings_hash
from h2g_points.utils.palette import GOLDEN, hsv_to_rgb

VERSION = 1
"""Bump when the algorithm changes, so that old caches are recomputed."""
_NOT_CACHE_KEYS = ("workers", "preview")


@dataclass
class ImageSupervision:
    """The supervision of one image (see the module docstring for the arrays)."""

    leaf_labels: np.ndarray
    parents: np.ndarray
    roots: np.ndarray
    depths: np.ndarray
    heights: np.ndarray | None = None
    settings: dict = field(default_factory=dict)
    settings_hash: str = ""
    stats: dict = field(default_factory=dict)

    @property
    def n_leaves(self) -> int:
        return int(self.roots.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.parents.shape[0])

    def ancestors(self, leaf: int) -> list[int]:
        """The leaf-to-root chain (leaf, parent, ..., root)."""
        out = [int(leaf)]
        while self.parents[out[-1]] >= 0:
            out.append(int(self.parents[out[-1]]))
        return out

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_savez(
            path,
            leaf_labels=self.leaf_labels.astype(np.int32),
            parents=self.parents.astype(np.int32),
            roots=self.roots.astype(np.int32),
            depths=self.depths.astype(np.int32),
            heights=(self.heights if self.heights is not None else np.zeros(self.n_nodes)).astype(np.float32),
            settings=np.array(json.dumps(self.settings, sort_keys=True)),
            settings_hash=np.array(self.settings_hash),
            stats=np.array(json.dumps(self.stats, sort_keys=True)),
        )


def load_supervision(path: str | os.PathLike) -> ImageSupervision:
    """Read ``WORK/supervision/<stem>.npz``; a malformed file is an InputError naming it."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable supervision file ({exc})") from None
    need = ("leaf_labels", "parents", "roots", "depths")
    missing = [k for k in need if k not in arrays]
    if missing:
        raise InputError(f"{path}: expected arrays {', '.join(need)}, missing {', '.join(missing)}")
    sup = ImageSupervision(
        leaf_labels=arrays["leaf_labels"].astype(np.int32),
        parents=arrays["parents"].astype(np.int32),
        roots=arrays["roots"].astype(np.int32),
        depths=arrays["depths"].astype(np.int32),
        heights=arrays["heights"].astype(np.float32) if "heights" in arrays else None,
        settings=json.loads(str(arrays["settings"])) if "settings" in arrays else {},
        settings_hash=str(arrays["settings_hash"]) if "settings_hash" in arrays else "",
        stats=json.loads(str(arrays["stats"])) if "stats" in arrays else {},
    )
    L, N = sup.n_leaves, sup.n_nodes
    if sup.leaf_labels.ndim != 2 or N < L or sup.depths.shape != (N,):
        raise InputError(
            f"{path}: inconsistent supervision (leaf_labels {sup.leaf_labels.shape}, parents [{N}], "
            f"roots [{L}], depths {sup.depths.shape})"
        )
    if sup.leaf_labels.size and (sup.leaf_labels.max() >= L or sup.leaf_labels.min() < -1):
        raise InputError(f"{path}: leaf_labels outside -1..{L - 1}")
    return sup


# ----------------------------------------------------------------------------------------------
# forests


def _group_tree(W: np.ndarray, flatten_gap: float) -> tuple[np.ndarray, np.ndarray]:
    t = spectral_tree(W, flatten_gap=flatten_gap)
    return t.parents, t.heights


def build_forest(
    leaves: LeafSet, z: np.ndarray, mode: str = "spectral", flatten_gap: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(parents [L + I], heights [L + I]) of the image's forest, one tree per root group.

    Leaves whose proposals share a root proposal form a group (the paper's root-induced group).

    - ``spectral`` (the paper's, default): each group's tree is :func:`spectral_tree` of the dense
      affinity ``max(0, z_u . z_v)`` over all its leaves; the containment structure inside a group
      is not used.
    - ``containment``: the proposals' containment forest is kept above the leaves (a proposal's
      children are its child proposals that hold leaves and its own leaf); a proposal with more than
      two children orders them by :func:`spectral_tree` over their area-weighted mean descriptors,
      and a proposal with one child is skipped. With weak descriptors (``builtin``) this keeps the
      nesting the proposals already found and lets the descriptors decide only among siblings.

    Internal nodes of a group are numbered after all leaves, group by group (groups ordered by
    their lowest leaf). A group of one leaf is that leaf alone (a root).
    """
    L = leaves.n_leaves
    parents: list[int] = [-1] * L
    heights: list[float] = [0.0] * L
    mroots = leaves.mask_roots()
    leaf_root = mroots[leaves.leaf_mask] if L else np.zeros(0, np.int64)
    areas = np.bincount(leaves.labels[leaves.labels >= 0].ravel(), minlength=L).astype(np.float64)
    groups: dict[int, list[int]] = {}
    for a in range(L):
        groups.setdefault(int(leaf_root[a]), []).append(a)

    def attach(sub_parents: np.ndarray, sub_heights: np.ndarray, members: list[int]) -> int:
        """Append a tree over ``members`` (its leaves) and return the node standing for its root."""
        k = len(members)
        ids = list(members) + [len(parents) + i for i in range(sub_parents.shape[0] - k)]
        parents.extend([-1] * (sub_parents.shape[0] - k))
        heights.extend(sub_heights[k:].tolist())
        top = -1
        for v, p in enumerate(sub_parents.tolist()):
            if p < 0:
                top = ids[v]
            else:
                parents[ids[v]] = ids[p]
        return top

    if mode == "spectral":
        for members in groups.values():
            if len(members) == 1:
                continue
            sub = z[members]
            p, h = _group_tree(affinity(sub), flatten_gap)
            attach(p, h, members)
    elif mode == "containment":
        M = leaves.mask_parents.shape[0]
        kids: list[list[int]] = [[] for _ in range(M)]
        for m in range(M):
            if leaves.mask_parents[m] >= 0:
                kids[int(leaves.mask_parents[m])].append(m)
        own = {int(m): a for a, m in enumerate(leaves.leaf_mask.tolist())}
        has = np.zeros(M, dtype=bool)
        for m in own:
            r = m
            while r >= 0 and not has[r]:
                has[r] = True
                r = int(leaves.mask_parents[r])

        def build(m: int) -> tuple[int, np.ndarray, float]:
            """(node, summed descriptor, area) of proposal m's subtree."""
            items = [build(c) for c in kids[m] if has[c]]
            if m in own:
                a = own[m]
                items.append((a, z[a] * areas[a], areas[a]))
            if len(items) == 1:
                return items[0]
            nodes = [it[0] for it in items]
            desc = l2_normalize(np.stack([it[1] for it in items]))
            p, h = _group_tree(affinity(desc), flatten_gap)
            top = attach(p, h, nodes)  # the sub-tree's leaves stand for `nodes`
            return top, sum(it[1] for it in items), sum(it[2] for it in items)

        for root in sorted({int(r) for r in leaf_root}, key=lambda r: min(groups[r])):
            build(root)
    else:
        raise InputError(
            f"config key 'supervision.tree_mode': expected 'spectral' or 'containment', got {mode!r}"
        )
    return np.asarray(parents, dtype=np.int64), np.asarray(heights, dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# one image


def _resize_cells(props: ProposalSet, shape: tuple[int, int]) -> ProposalSet:
    if props.shape == shape:
        return props
    h, w = shape
    cells = cv2.resize(props.cells, (w, h), interpolation=cv2.INTER_NEAREST)
    return ProposalSet(cells.astype(np.int32), props.members)


def supervise_image(
    image: np.ndarray, cfg, *, stem: str = "image", scene_dir: str | os.PathLike | None = None
) -> ImageSupervision:
    """The supervision of one image (uint8 [H, W, 3] RGB); ``cfg`` is a SupervisionConfig."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image {stem}: expected uint8 [H, W, 3] RGB, got {image.dtype} {image.shape}")
    H, W = image.shape[:2]
    t0 = time.perf_counter()
    if cfg.max_side and max(H, W) > cfg.max_side:
        s = cfg.max_side / max(H, W)
        h, w = max(1, round(H * s)), max(1, round(W * s))
        small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    else:
        h, w, small = H, W, image
    src = small if cfg.proposals in ("builtin", "sam") else image  # precomputed masks: view size
    props = _resize_cells(image_proposals(src, cfg, stem=stem, scene_dir=scene_dir), (h, w))
    t1 = time.perf_counter()
    leaves = build_leaves(props, cfg.containment, cfg.closing_kernel, cfg.min_leaf_area)
    t2 = time.perf_counter()
    z = leaf_descriptors(small, leaves.labels, leaves.n_leaves, cfg, stem=stem)
    t3 = time.perf_counter()
    parents, heights = build_forest(leaves, z, cfg.tree_mode, cfg.flatten_gap)
    t4 = time.perf_counter()
    labels = leaves.labels
    if (h, w) != (H, W):
        labels = cv2.resize(labels, (W, H), interpolation=cv2.INTER_NEAREST)
    L = leaves.n_leaves
    roots = node_roots(parents)[:L] if L else np.zeros(0, np.int64)
    stats = {
        "proposals": props.n_masks,
        "leaves": L,
        "nodes": int(parents.shape[0]),
        "trees": int(len(set(roots.tolist()))),
        "unlabeled": float((labels < 0).mean()),
        "seconds": {
            "proposals": t1 - t0,
            "leaves": t2 - t1,
            "descriptors": t3 - t2,
            "trees": t4 - t3,
        },
    }
    return ImageSupervision(
        leaf_labels=labels.astype(np.int32),
        parents=parents.astype(np.int32),
        roots=roots.astype(np.int32),
        depths=node_depths(parents).astype(np.int32),
        heights=heights.astype(np.float32),
        stats=stats,
    )


# ----------------------------------------------------------------------------------------------
# previews


def leaf_colours(sup: ImageSupervision) -> tuple[np.ndarray, np.ndarray]:
    """(per-leaf RGB by tree position, per-leaf RGB by root) uint8 [L, 3] each.

    Every tree gets a hue band; its leaves take hues in depth-first order inside the band, so that
    leaves meeting low in the tree get close colours (as in the paper's overview figure).
    """
    L = sup.n_leaves
    if L == 0:
        return np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.uint8)
    kids: list[list[int]] = [[] for _ in range(sup.n_nodes)]
    for v, p in enumerate(sup.parents.tolist()):
        if p >= 0:
            kids[p].append(v)
    roots = [v for v in range(sup.n_nodes) if sup.parents[v] < 0]
    hue = np.zeros(L)
    sat = np.zeros(L)
    root_hue = np.zeros(L)
    for r_i, r in enumerate(roots):
        order = []
        stack = [r]
        while stack:
            v = stack.pop()
            if v < L:
                order.append(v)
            stack.extend(reversed(kids[v]))
        base = (r_i * GOLDEN) % 1.0
        band = 0.12 if len(order) > 1 else 0.0
        for k, a in enumerate(order):
            t = k / max(len(order) - 1, 1)
            hue[a] = (base + band * (t - 0.5)) % 1.0
            sat[a] = 0.45 + 0.5 * ((k * 0.37) % 1.0)
            root_hue[a] = base
    by_tree = hsv_to_rgb(hue, sat, 0.95)
    by_root = hsv_to_rgb(root_hue, 0.75, 0.9)
    return by_tree, by_root


def preview_image(image: np.ndarray, sup: ImageSupervision) -> np.ndarray:
    """uint8 [H, 3W, 3]: the photo | leaves coloured by tree | leaves coloured by root, edges dark."""
    lab = sup.leaf_labels
    by_tree, by_root = leaf_colours(sup)
    panels = [image]
    edge = np.zeros(lab.shape, bool)
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[1:, :] |= lab[1:, :] != lab[:-1, :]
    for col in (by_tree, by_root):
        p = (0.35 * image).astype(np.uint8)  # unlabeled pixels: the dimmed photo
        inside = lab >= 0
        if col.shape[0]:
            p[inside] = (0.7 * col[lab[inside]] + 0.3 * image[inside]).astype(np.uint8)
        p[edge] = 20
        panels.append(p)
    return np.concatenate(panels, axis=1)


# ----------------------------------------------------------------------------------------------
# scenes


def _file_fingerprint(path: Path | None) -> list | None:
    if path is None or not path.exists():
        return None
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file())
        return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]
    st = path.stat()
    return [path.name, st.st_size, st.st_mtime_ns]


def _checkpoint_fingerprint(folder: str) -> list | None:
    p = Path(folder)
    if not folder or not p.is_dir():
        return None
    return [[f.name, f.stat().st_size, f.stat().st_mtime_ns] for f in sorted(p.iterdir()) if f.is_file()]


def image_settings(cfg, view, scene_dir: Path) -> dict:
    """Everything the supervision of ``view`` depends on (hashed for the cache)."""
    sup = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name not in _NOT_CACHE_KEYS}
    out = {
        "version": VERSION,
        "supervision": sup,
        "view": {"name": view.name, "width": int(view.width), "height": int(view.height)},
        "image_file": _file_fingerprint(getattr(view, "path", None)),
    }
    if cfg.proposals == "folder":
        out["proposals_file"] = _file_fingerprint(folder_entry(Path(cfg.proposals_path), view.stem))
    if cfg.proposals == "oracle":
        out["proposals_file"] = _file_fingerprint(folder_entry(oracle_folder(scene_dir), view.stem))
    if cfg.proposals == "sam":
        out["sam"] = _checkpoint_fingerprint(cfg.sam_checkpoint)
    if cfg.descriptors == "dino":
        out["dino"] = _checkpoint_fingerprint(cfg.dino_checkpoint)
    if cfg.descriptors == "folder":
        d = Path(cfg.descriptors_path)
        f = d / f"{view.stem}.npy"
        out["features_file"] = _file_fingerprint(f if f.exists() else d / f"{view.stem}.npz")
    return out


def cached_hash(path: Path) -> str | None:
    """settings_hash of an existing supervision file (None if absent or unreadable)."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return str(data["settings_hash"]) if "settings_hash" in data.files else None
    except (OSError, ValueError, KeyError):
        return None


def _worker_init(threads: int) -> None:
    """Each worker uses ``threads`` threads (torch, imported later for SAM/DINO, reads the variable)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    cv2.setNumThreads(threads)


def _run_one(task: dict) -> dict:
    """Supervise one image and write its files (runs in a worker process or in this one)."""
    name = task["name"]
    try:
        cfg = task["cfg"]
        image = task["image"]
        sup = supervise_image(image, cfg, stem=task["stem"], scene_dir=task["scene_dir"])
        sup.settings = task["settings"]
        sup.settings_hash = task["hash"]
        sup.save(task["out"])
        if cfg.preview:
            atomic_write_image(task["preview"], preview_image(image, sup))
        return {"name": name, "stats": sup.stats}
    except InputError as exc:
        return {"name": name, "input_error": str(exc)}
    except Exception as exc:  # a crash names its image
        return {"name": name, "error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()}


def supervise_scene(scene_dir: str | os.PathLike, work_dir: str | os.PathLike, cfg) -> list[Path]:
    """Supervision of every view of a scene into ``WORK/supervision/<stem>.npz``; their paths.

    ``cfg`` is the whole :class:`~h2g_points.config.Config` (or a SupervisionConfig; the scene is then
    loaded with default scene settings). Files whose settings are unchanged are reused; the others
    are computed in ``supervision.workers`` processes with a progress bar, and a failure names its
    image. Previews go to ``WORK/supervision/preview/<stem>.png``.
    """
    from h2g_points.config import apply_num_threads
    from h2g_points.layout import WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.utils.progress import progress

    apply_num_threads(cfg)
    scfg = getattr(cfg, "supervision", cfg)
    scene_cfg = getattr(cfg, "scene", None)
    scene_dir = Path(scene_dir)
    work = WorkDir(work_dir)
    work.bind_scene(scene_dir)
    scene = load_scene(scene_dir, scene_cfg)
    views = scene.views if scfg.views == "all" else scene.train_views
    if not views:
        raise InputError(f"{scene_dir}: no views to supervise (supervision.views={scfg.views!r})")
    stems = [v.stem for v in scene.views]
    if scfg.proposals == "folder":
        if not scfg.proposals_path:
            raise InputError(
                "config key 'supervision.proposals_path': expected a folder of masks for proposals='folder', got ''"
            )
        check_folder_names(Path(scfg.proposals_path), stems, "supervision.proposals_path")
    elif scfg.proposals == "oracle":
        if not oracle_folder(scene_dir).is_dir():
            raise InputError(
                f"{scene_dir}: proposals='oracle' needs gt/oracle_proposals/ (a synthetic scene from 'h2g-points synth')"
            )
        check_folder_names(oracle_folder(scene_dir), stems, "oracle proposals")
    elif scfg.proposals == "sam":
        from h2g_points.supervision.proposals import load_sam

        load_sam(scfg.sam_checkpoint, scfg.model_device)  # fail early on a bad checkpoint
    if scfg.descriptors == "dino":
        from h2g_points.supervision.descriptors import load_dino

        load_dino(scfg.dino_checkpoint, scfg.model_device)

    paths, todo = [], []
    reused = 0
    for v in views:
        out = work.supervision_file(v.stem)
        settings = image_settings(scfg, v, scene_dir)
        h = settings_hash(settings)
        paths.append(out)
        if cached_hash(out) == h and (not scfg.preview or (work.preview_dir / f"{v.stem}.png").exists()):
            reused += 1
            continue
        todo.append((v, settings, h))

    def tasks():
        for v, settings, h in todo:
            yield {
                "name": v.name,
                "stem": v.stem,
                "image": v.load_image() if hasattr(v, "load_image") else v.image,
                "cfg": scfg,
                "scene_dir": str(scene_dir),
                "settings": settings,
                "hash": h,
                "out": str(work.supervision_file(v.stem)),
                "preview": str(work.preview_dir / f"{v.stem}.png"),
            }

    t0 = time.perf_counter()
    results = []
    bar = progress(total=len(todo), desc="supervision", unit="image")
    try:
        if scfg.workers > 1 and len(todo) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("spawn")  # no fork after torch/OpenMP start-up
            with ProcessPoolExecutor(
                scfg.workers, mp_context=ctx, initializer=_worker_init, initargs=(1,)
            ) as ex:
                pending = set()
                it = tasks()
                for task in it:  # keep at most 2 images per worker in flight (memory)
                    pending.add(ex.submit(_run_one, task))
                    if len(pending) >= 2 * scfg.workers:
                        results += _collect(pending, bar)
                while pending:
                    results += _collect(pending, bar, wait_all=True)
        else:
            for task in tasks():
                r = _run_one(task)
                _check(r)
                results.append(r)
                bar.update(1)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    if todo:
        per = [r["stats"] for r in results]
        work.update_meta(
            supervision={
                "images": len(views),
                "computed": len(todo),
                "reused": reused,
                "seconds": elapsed,
                "seconds_per_image": elapsed / len(todo),
                "mean_leaves": float(np.mean([p["leaves"] for p in per])),
                "mean_proposals": float(np.mean([p["proposals"] for p in per])),
                "proposals": scfg.proposals,
                "descriptors": scfg.descriptors,
                "tree_mode": scfg.tree_mode,
            }
        )
    return paths


def _check(r: dict) -> None:
    if "input_error" in r:
        raise InputError(f"image {r['name']}: {r['input_error']}")
    if "error" in r:
        raise RuntimeError(f"supervision of image {r['name']} failed: {r['error']}\n{r['trace']}")


def _collect(pending: set, bar, wait_all: bool = False) -> list[dict]:
    from concurrent.futures import FIRST_COMPLETED, wait

    done, _ = wait(pending, return_when=FIRST_COMPLETED)
    out = []
    for f in done:
        pending.discard(f)
        r = f.result()
        _check(r)
        out.append(r)
        bar.update(1)
    return out
