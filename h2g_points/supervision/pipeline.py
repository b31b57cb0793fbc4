"""The supervision of every view of a scene (``h2g-points supervise``), its cache in the work folder
and its worker processes. One image's supervision is built in :mod:`.build`, stored as in
:mod:`.format` and previewed as in :mod:`.preview`.

A file is reused when its ``settings_hash`` matches (config section ``supervision`` without
``workers``/``preview``, the view's name and size, the image file's size and time, the precomputed
masks' / features' files, the cues it used, the code version); otherwise it is recomputed.

**Cues.** With ``supervision.geometry`` on and the colour stage's splats in the work folder
(``WORK/colour/splats.npz``), every view's depth, normals and visible 3D segments are rendered from
them (:mod:`.geometry`; the splats are segmented in 3D once per scene, :mod:`.proposals3d`, cached in
``WORK/supervision/geometry/segments3d.npz``). Without fitted splats the image-only cues are used and one log
line says so. Which cues a file used is recorded in its settings (``cues``: the switches and the
content hash of the splat file) and in ``meta.json``; fitting the splats later, or refitting them,
changes the cues and so recomputes the files.
"""

from __future__ import annotations

import dataclasses
import os
import time
import traceback
from pathlib import Path

import cv2
import numpy as np

from h2g_points.errors import InputError
from h2g_points.supervision.build import build_forest, supervise_image
from h2g_points.supervision.format import ImageSupervision, load_supervision
from h2g_points.supervision.preview import leaf_colours, preview_image
from h2g_points.supervision.proposals import check_folder_names, folder_entry, oracle_folder
from h2g_points.utils.io import atomic_write_image, settings_hash

__all__ = [  # the last six live in build, format and preview; importable from here as before
    "VERSION",
    "cached_hash",
    "image_settings",
    "supervise_scene",
    "ImageSupervision",
    "build_forest",
    "leaf_colours",
    "load_supervision",
    "preview_image",
    "supervise_image",
]

VERSION = 2
"""Bump when the algorithm changes, so that old caches are recomputed."""
_NOT_CACHE_KEYS = ("workers", "preview")
SEGMENTS_FILE = "segments3d.npz"
_GEOMETRY_3D_KEYS = (
    "geometry_radii",
    "geometry_plane_tol",
    "geometry_plane_min_frac",
    "geometry_inner_min_frac",
    "geometry_max_planes",
    "geometry_dense",
    "geometry_border_reach",
    "geometry_grounded_roots",
    "geometry_child_within",
    "geometry_room_shell",
    "geometry_walls",
    "geometry_through",
    "geometry_up",
    "geometry_merge_pieces",
)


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
    if "tree_mode" in sup:
        sup["tree_mode"] = cfg.resolved_tree_mode()  # 'auto' caches as the mode it runs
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


def _content_hash(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


class SceneGeometry:
    """The fitted splats of a work folder and their 3D segmentation, when the cues ask for them."""

    def __init__(self, splats=None, segmentation=None, cues: dict | None = None):
        self.splats = splats
        self.segmentation = segmentation
        self.cues = cues or {"geometry": False}

    @property
    def active(self) -> bool:
        return self.splats is not None

    def view(self, view, scfg):
        """The ViewGeometry of ``view`` at the supervision's working size (None: no geometry)."""
        if not self.active:
            return None
        from h2g_points.supervision.geometry import fill_segment_holes, render_view_geometry, working_size

        h, w = working_size(int(view.height), int(view.width), scfg)
        geom = render_view_geometry(
            self.splats, view, h, w, normals=scfg.geometry_normals, segmentation=self.segmentation
        )
        if scfg.geometry_fill_holes > 0:
            geom = fill_segment_holes(
                geom, scfg.geometry_fill_holes, scfg.geometry_jump, scfg.geometry_crease_deg
            )
        return geom


def scene_geometry(work, scfg, views, seed: int = 0) -> SceneGeometry:
    """The cues of this work folder: the fitted splats and their 3D segmentation (cached) when
    ``supervision.geometry`` is on and the splats exist; otherwise image-only (one log line)."""
    from h2g_points.utils.log import note

    wanted = scfg.geometry and (scfg.geometry_edges or scfg.geometry_proposals3d or scfg.geometry_descriptors)
    if not wanted:
        return SceneGeometry(cues={"geometry": False})
    if scfg.proposals != "builtin" and not scfg.geometry_with_given:
        return SceneGeometry(cues={"geometry": False, "reason": f"{scfg.proposals} proposals"})
    if not work.splats_file.exists():
        note(
            f"supervision: no fitted splats in {work.splats_file} (the colour stage has not run): "
            "image-only cues (colour and texture); 'h2g-points run' fits the splats first"
        )
        return SceneGeometry(cues={"geometry": False, "reason": "no fitted splats"})
    from h2g_points.splats import Splats

    splats = Splats.load(work.splats_file)
    cues = {
        "geometry": True,
        "edges": bool(scfg.geometry_edges and scfg.proposals == "builtin"),
        "proposals3d": bool(scfg.geometry_proposals3d),
        "descriptors": bool(scfg.geometry_descriptors),
        "normals": scfg.geometry_normals,
        "splats": _content_hash(work.splats_file),
    }
    seg = None
    if scfg.geometry_proposals3d:
        from h2g_points.supervision.proposals3d import Segmentation3D, segment_splats

        settings = {
            "version": VERSION,
            "splats": cues["splats"],
            "params": {k: getattr(scfg, k) for k in _GEOMETRY_3D_KEYS},
            "cameras": settings_hash([np.asarray(v.cam_from_world).round(6).tolist() for v in views]),
            "seed": seed,
        }
        h = settings_hash(settings)
        path = work.supervision_dir / "geometry" / SEGMENTS_FILE
        if cached_hash(path) == h:
            seg = Segmentation3D.load(path)
        else:
            seg = segment_splats(splats, views, scfg, seed=seed)
            path.parent.mkdir(parents=True, exist_ok=True)
            seg.save(path, settings_hash=np.array(h))
        cues["segments"] = h
    return SceneGeometry(splats, seg, cues)


def cached_hash(path: Path) -> str | None:
    """settings_hash of an existing supervision file (None if absent or unreadable)."""
    if not path.exists():
        return None
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
            return str(data["settings_hash"]) if "settings_hash" in data.files else None
    except Exception:  # a 0-byte or truncated file: zipfile, zlib and EOF errors
        return None


def _cache_is_whole(path: Path) -> bool:
    """Whether a supervision file reads back whole (every array, the forest checked)."""
    try:
        load_supervision(path)
    except InputError:
        return False
    return True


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
        geometry = task.get("geometry")
        sup = supervise_image(image, cfg, stem=task["stem"], scene_dir=task["scene_dir"], geometry=geometry)
        sup.settings = task["settings"]
        sup.settings_hash = task["hash"]
        sup.save(task["out"])
        if cfg.preview:
            atomic_write_image(task["preview"], preview_image(image, sup, geometry))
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
    from h2g_points.scene.resolution import load_working_scene
    from h2g_points.utils.progress import progress

    apply_num_threads(cfg)
    scfg = getattr(cfg, "supervision", cfg)
    scene_cfg = getattr(cfg, "scene", None)
    from h2g_points.utils.io import check_writable, remove_stale_tmp
    from h2g_points.utils.log import note

    scene_dir = Path(scene_dir)
    work = WorkDir(work_dir)
    check_writable(work.root, "work folder")
    work.check_scene(scene_dir)
    work.read_meta()  # a damaged meta.json is named before the work starts
    colour = getattr(cfg, "colour", None)
    scene = load_working_scene(  # checked before anything is written
        scene_dir, scene_cfg, colour.image_scale if colour is not None else None
    )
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

    work.bind_scene(scene_dir)
    for folder in (work.root, work.supervision_dir, work.preview_dir):
        remove_stale_tmp(folder)
    geo = scene_geometry(work, scfg, scene.train_views or views, seed=int(getattr(cfg, "seed", 0)))
    paths, todo = [], []
    reused = 0
    for v in views:
        out = work.supervision_file(v.stem)
        settings = image_settings(scfg, v, scene_dir)
        settings["cues"] = geo.cues
        h = settings_hash(settings)
        paths.append(out)
        if out.exists() and (cached_hash(out) is None or not _cache_is_whole(out)):
            note(f"{out}: damaged (it does not read back whole), computing it again")
        elif cached_hash(out) == h and (not scfg.preview or (work.preview_dir / f"{v.stem}.png").exists()):
            reused += 1
            continue
        todo.append((v, settings, h))

    def tasks():
        for v, settings, h in todo:
            yield {
                "name": v.name,
                "stem": v.stem,
                "image": v.load_image() if hasattr(v, "load_image") else v.image,
                "geometry": geo.view(v, scfg),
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
                "tree_mode": scfg.resolved_tree_mode(),
                "cues": geo.cues,
                "mean_proposals3d": float(np.mean([p.get("proposals3d", 0) for p in per])),
                "mean_straddling_dropped": float(np.mean([p.get("straddling_dropped", 0) for p in per])),
                "segments3d": geo.segmentation.info if geo.segmentation is not None else None,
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
