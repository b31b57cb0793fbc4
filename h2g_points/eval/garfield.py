"""GARField's 3D Completeness annotation layout: reader, and a writer for the synthetic scenes.

One query set is a folder with three files (GARField's benchmark ships one per scene; a folder of
such folders is read as several query sets):

``camera_path.json``
    nerfstudio's camera-path format, as read by nerfstudio's ``get_path_from_json``
    (nerfstudio/cameras/camera_paths.py): ``render_width``, ``render_height`` and a list
    ``camera_path`` whose entries hold ``camera_to_world`` (16 floats, a row-major 4x4, read there as
    ``tensor(...).view(4, 4)``) and ``fov``, the vertical field of view in degrees; the focal length
    is ``0.5 * render_height / tan(fov / 2)`` (``three_js_perspective_camera_focal_length``) and the
    principal point the image centre. Camera axes are nerfstudio's / OpenGL's (x right, y up, looking
    down -z); :func:`cam_from_world_opencv` turns them into this package's OpenCV ``cam_from_world``.
    Entry i is evaluation view i.
``groundtruth.json``
    COCO: ``images`` (``id`` = view index, ``width``, ``height``), ``categories`` (``id`` = hierarchy
    level, ``name``), ``annotations`` with ``image_id``, ``category_id`` and ``segmentation`` as RLE
    (``{"size": [h, w], "counts": str | list}``, column-major, the COCO mask API's encoding, decoded
    here by a port of its ``rleFrString`` and checked against pycocotools) or
    polygons (``[[x0, y0, x1, y1, ...], ...]``). Masks of the same view and level are merged (OR).
``experiment_info.json``
    ``click_position``: the query pixel ``[x, y]`` of every view (a list of V pairs; one pair is used
    for every view); ``levels``: the evaluated levels (category ids, or category names).

plus a 4x4 ``colmap_from_garfield`` transform from the camera path's world frame to the scene's
COLMAP frame (given with ``--transform``, or a file ``colmap_from_garfield.json`` in the folder that
the writer puts there). GARField's own evaluation scripts are not public (openvdb/fvdb-examples
issue #22 reports having to ask the authors for them), so the layout above is the one described by
this project's issue 8 and the paper's appendix B.1; the readers accept the variants noted on each
function and name the file and field when something else is found.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.utils.rle import rle_decode, rle_encode

CAMERA_PATH = "camera_path.json"
GROUNDTRUTH = "groundtruth.json"
EXPERIMENT_INFO = "experiment_info.json"
TRANSFORM = "colmap_from_garfield.json"

# nerfstudio / OpenGL camera axes (x right, y up, z back) <-> OpenCV (x right, y down, z forward)
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------------------------
# cameras


@dataclass
class EvalCamera:
    """A camera to render (the attributes of ``h2g_points.scene.View`` that a renderer needs)."""

    name: str
    width: int
    height: int
    K: np.ndarray  # float64 [3, 3]
    cam_from_world: np.ndarray  # float64 [4, 4], OpenCV axes, COLMAP frame

    @property
    def stem(self) -> str:
        return self.name.replace("/", "__")


def intrinsics_from_fov(fov_deg: float, width: int, height: int) -> np.ndarray:
    """nerfstudio's pinhole from a vertical fov: f = 0.5 H / tan(fov / 2), centre (W/2, H/2)."""
    f = 0.5 * height / np.tan(np.deg2rad(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def fov_from_intrinsics(K: np.ndarray, width: int, height: int, tol: float = 1e-3) -> float:
    """Vertical fov (degrees) of a pinhole that nerfstudio's camera path can hold, or InputError."""
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(fx - fy) > tol * fy or abs(cx - width / 2) > 0.5 or abs(cy - height / 2) > 0.5:
        raise InputError(
            f"camera K: expected square pixels and a centred principal point for a nerfstudio camera path, "
            f"got fx={fx:.3f} fy={fy:.3f} cx={cx:.2f} cy={cy:.2f} for {width}x{height}"
        )
    return float(np.rad2deg(2.0 * np.arctan(0.5 * height / fy)))


def _rigid_part(m: np.ndarray) -> np.ndarray:
    """Remove a uniform scale from a similarity 4x4 (the translation, a camera centre, is kept)."""
    m = np.array(m, dtype=np.float64)
    s = np.cbrt(np.linalg.det(m[:3, :3]))
    if not np.isfinite(s) or s <= 0:
        raise InputError(f"camera pose: expected a rotation (times a positive scale), got det {s**3:.3g}")
    m[:3, :3] /= s
    return m


def cam_from_world_opencv(camera_to_world_gl: np.ndarray, colmap_from_garfield: np.ndarray) -> np.ndarray:
    """OpenCV ``cam_from_world`` in the COLMAP frame from a nerfstudio ``camera_to_world``.

    ``colmap_from_garfield`` may be a similarity (scale, rotation, translation): the camera centre is
    mapped by it and the orientation by its rotation, so the result is rigid.
    """
    c2w_cv = np.asarray(camera_to_world_gl, dtype=np.float64) @ GL_FROM_CV
    c2w = _rigid_part(np.asarray(colmap_from_garfield, dtype=np.float64) @ c2w_cv)
    return np.linalg.inv(c2w)


def camera_to_world_gl(cam_from_world: np.ndarray, colmap_from_garfield: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cam_from_world_opencv`: the nerfstudio ``camera_to_world`` in GARField space."""
    c2w_cv = np.linalg.inv(np.asarray(cam_from_world, dtype=np.float64))
    garfield_from_colmap = np.linalg.inv(np.asarray(colmap_from_garfield, dtype=np.float64))
    c2w = garfield_from_colmap @ c2w_cv
    s = np.cbrt(np.linalg.det(c2w[:3, :3]))
    c2w[:3, :3] /= s  # nerfstudio's camera_to_world is rigid too
    return c2w @ GL_FROM_CV  # GL_FROM_CV is its own inverse


def project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [P, 2] (x, y; centres at +0.5) and depths [P] of world points [P, 3]."""
    p = np.asarray(points, dtype=np.float64)
    cam = p @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ np.asarray(K, dtype=np.float64).T)[:, :2] / z[:, None]
    return uv, z


def read_transform(path: str | os.PathLike) -> np.ndarray:
    """``colmap_from_garfield`` from a JSON file.

    Accepted: a 4x4 (or 3x4) nested list; ``{"colmap_from_garfield": 4x4}``; or nerfstudio's
    ``dataparser_transforms.json`` (``{"transform": 3x4, "scale": s}``, which maps the data frame to
    nerfstudio's, so it is inverted here: valid when the data frame is the COLMAP frame).
    """
    path = Path(path)
    data = _read_json(path)

    def as_4x4(m, what):
        a = np.asarray(m, dtype=np.float64)
        if a.shape == (3, 4):
            a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
        if a.shape != (4, 4) or not np.all(np.isfinite(a)):
            raise InputError(
                f"{path}: expected {what} as a 4x4 (or 3x4) matrix of numbers, got shape {list(a.shape)}"
            )
        if abs(np.linalg.det(a[:3, :3])) < 1e-12:
            raise InputError(f"{path}: {what} is singular")
        return a

    try:
        if isinstance(data, list):
            return as_4x4(data, "colmap_from_garfield")
        if isinstance(data, dict) and "colmap_from_garfield" in data:
            return as_4x4(data["colmap_from_garfield"], "colmap_from_garfield")
        if isinstance(data, dict) and "transform" in data:
            ns_from_data = as_4x4(data["transform"], "transform")
            scale = float(data.get("scale", 1.0))
            ns_from_data = np.diag([scale, scale, scale, 1.0]) @ ns_from_data
            return np.linalg.inv(ns_from_data)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: expected a 4x4 matrix of numbers: {exc}") from None
    raise InputError(
        f"{path}: expected a 4x4 list, {{'colmap_from_garfield': 4x4}} or {{'transform': 3x4, 'scale': s}}, "
        f"got {type(data).__name__} with keys {sorted(data) if isinstance(data, dict) else '-'}"
    )


def read_camera_path(path: str | os.PathLike, colmap_from_garfield: np.ndarray) -> list[EvalCamera]:
    """The evaluation cameras of a nerfstudio ``camera_path.json`` in the COLMAP frame."""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with render_width, render_height, camera_path")
    try:
        w, h = int(data["render_width"]), int(data["render_height"])
        entries = data["camera_path"]
    except KeyError as exc:
        raise InputError(f"{path}: expected key {exc.args[0]!r} (nerfstudio camera path)") from None
    except (TypeError, ValueError):
        raise InputError(f"{path}: expected integer render_width and render_height") from None
    if w <= 0 or h <= 0:
        raise InputError(f"{path}: expected a positive render size, got {w}x{h}")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path}: expected a non-empty list 'camera_path'")
    if str(data.get("camera_type", "perspective")) != "perspective":
        raise InputError(f"{path}: expected camera_type 'perspective', got {data['camera_type']!r}")
    cams = []
    for i, e in enumerate(entries):
        try:
            c2w = np.asarray(e["camera_to_world"], dtype=np.float64)
            fov = float(e["fov"])
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"{path}: camera_path[{i}]: expected 'camera_to_world' (16 numbers) and 'fov' (degrees)"
            ) from None
        if c2w.size != 16 or not np.all(np.isfinite(c2w)):
            raise InputError(
                f"{path}: camera_path[{i}].camera_to_world: expected 16 finite numbers, got {c2w.size}"
            )
        if not 0.0 < fov < 180.0:
            raise InputError(f"{path}: camera_path[{i}].fov: expected degrees in (0, 180), got {fov}")
        cams.append(
            EvalCamera(
                name=f"view_{i}",
                width=w,
                height=h,
                K=intrinsics_from_fov(fov, w, h),
                cam_from_world=cam_from_world_opencv(c2w.reshape(4, 4), colmap_from_garfield),
            )
        )
    return cams


def write_camera_path(
    path: str | os.PathLike, cameras: Sequence, colmap_from_garfield: np.ndarray | None = None
) -> Path:
    """Write cameras (``width``, ``height``, ``K``, ``cam_from_world``; one size) as a nerfstudio camera path."""
    from h2g_points.utils.io import atomic_write_json

    t = np.eye(4) if colmap_from_garfield is None else np.asarray(colmap_from_garfield, dtype=np.float64)
    if not cameras:
        raise InputError("write_camera_path: expected at least one camera")
    w, h = int(cameras[0].width), int(cameras[0].height)
    entries = []
    for c in cameras:
        if (int(c.width), int(c.height)) != (w, h):
            raise InputError(
                f"camera {getattr(c, 'name', '?')}: expected every view at {w}x{h} (one render size), got {c.width}x{c.height}"
            )
        entries.append(
            {
                "camera_to_world": camera_to_world_gl(c.cam_from_world, t).reshape(-1).tolist(),
                "fov": fov_from_intrinsics(c.K, w, h),
                "aspect": w / h,
            }
        )
    return atomic_write_json(
        path, {"camera_type": "perspective", "render_width": w, "render_height": h, "camera_path": entries}
    )


# ----------------------------------------------------------------------------------------------
# COCO masks


def polygons_decode(
    polygons: Sequence[Sequence[float]], height: int, width: int, where: str = "segmentation"
):
    """Boolean mask [H, W] of COCO polygons: a pixel is inside when its centre is (even-odd rule);
    the parts are merged. pycocotools' ``frPyObjects`` rasterises differently on the boundary: the two
    agree exactly on axis-aligned integer polygons and up to a few boundary pixels otherwise (tested)."""
    mask = np.zeros((height, width), dtype=bool)
    ys = np.arange(height) + 0.5
    xs = np.arange(width) + 0.5
    for j, poly in enumerate(polygons):
        p = np.asarray(poly, dtype=np.float64).ravel()
        if p.size < 6 or p.size % 2:
            raise InputError(f"{where}[{j}]: expected a polygon of >= 3 (x, y) pairs, got {p.size} numbers")
        x0, y0 = p[0::2], p[1::2]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        # edges crossing each scanline (half-open in y so that shared vertices count once)
        lo, hi = np.minimum(y0, y1), np.maximum(y0, y1)
        crosses = (ys[:, None] >= lo[None, :]) & (ys[:, None] < hi[None, :])  # [H, E]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ys[:, None] - y0[None, :]) / (y1 - y0)[None, :]
        xcross = np.where(crosses, x0[None, :] + t * (x1 - x0)[None, :], np.inf)
        xcross.sort(axis=1)
        ncross = crosses.sum(axis=1)
        inside = np.zeros((height, width), dtype=bool)
        for r in np.flatnonzero(ncross):
            xc = xcross[r, : ncross[r]]
            # pixel centres x with an odd number of crossings to their left
            inside[r] = (np.searchsorted(xc, xs, side="right") % 2) == 1
        mask |= inside  # the parts of one annotation are merged (union), as pycocotools' annToRLE
    return mask


def decode_segmentation(seg, height: int, width: int, where: str = "segmentation") -> np.ndarray:
    """A COCO ``segmentation`` (RLE dict or polygon list) as a boolean mask [H, W]."""
    if isinstance(seg, dict):
        m = rle_decode(seg, where)
        if m.shape != (height, width):
            raise InputError(f"{where}: RLE size {list(m.shape)} differs from the image's {[height, width]}")
        return m
    if isinstance(seg, list):
        if seg and not isinstance(seg[0], (list, tuple)):
            seg = [seg]
        return polygons_decode(seg, height, width, where)
    raise InputError(f"{where}: expected an RLE object or a list of polygons, got {type(seg).__name__}")


# ----------------------------------------------------------------------------------------------
# query sets


@dataclass
class QuerySet:
    """One GARField query: V views, a query pixel per view, merged masks per level and view."""

    root: Path
    cameras: list[EvalCamera]
    clicks: list[tuple[float, float]]
    levels: list[str]  # level names in the order of experiment_info's levels
    masks: dict[str, list[np.ndarray | None]] = field(default_factory=dict)  # level -> V masks
    all_masks: list[list[np.ndarray]] = field(default_factory=list)  # per view: every merged mask


def _read_json(path: Path):
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path}: expected UTF-8 JSON, found a byte that is not UTF-8 at offset {exc.start}"
        ) from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None


def is_query_folder(folder: str | os.PathLike) -> bool:
    folder = Path(folder)
    return any((folder / n).exists() for n in (CAMERA_PATH, GROUNDTRUTH, EXPERIMENT_INFO))


def find_query_folders(root: str | os.PathLike) -> list[Path]:
    """The query-set folders under ``root``: itself, or its immediate subfolders (sorted)."""
    root = Path(root)
    if is_query_folder(root):
        return [root]
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and is_query_folder(p))


def read_query_set(folder: str | os.PathLike, colmap_from_garfield: np.ndarray | None = None) -> QuerySet:
    """Read one GARField query folder. Without a transform, ``colmap_from_garfield.json`` in the
    folder (or its parent) is used; if there is none, InputError asks for ``--transform``."""
    folder = Path(folder)
    if colmap_from_garfield is None:
        for cand in (folder / TRANSFORM, folder.parent / TRANSFORM):
            if cand.exists():
                colmap_from_garfield = read_transform(cand)
                break
        else:
            raise InputError(
                f"{folder}: GARField layout needs the transform from its camera space to the COLMAP frame: "
                f"pass --transform FILE (a 4x4 JSON) or put {TRANSFORM} in the folder"
            )
    cams = read_camera_path(folder / CAMERA_PATH, colmap_from_garfield)
    v = len(cams)

    info_path = folder / EXPERIMENT_INFO
    info = _read_json(info_path)
    if not isinstance(info, dict) or "click_position" not in info:
        raise InputError(f"{info_path}: expected an object with 'click_position' ([x, y] per view)")
    try:
        clicks_raw = np.asarray(info["click_position"], dtype=np.float64) if info["click_position"] else None
    except (TypeError, ValueError):  # ragged lists, strings
        clicks_raw = None
    if clicks_raw is None or clicks_raw.ndim not in (1, 2) or clicks_raw.shape[-1] != 2:
        raise InputError(f"{info_path}: click_position: expected [x, y] or a list of [x, y] per view")
    if clicks_raw.ndim == 1:
        clicks_raw = np.repeat(clicks_raw[None], v, axis=0)
    if clicks_raw.shape[0] != v:
        raise InputError(
            f"{info_path}: click_position: expected one [x, y] per view of {CAMERA_PATH} ({v}), got {clicks_raw.shape[0]}"
        )
    clicks = [(float(x), float(y)) for x, y in clicks_raw]
    for i, (x, y) in enumerate(clicks):
        if not (0 <= x < cams[i].width and 0 <= y < cams[i].height):
            raise InputError(
                f"{info_path}: click_position[{i}] = [{x}, {y}]: expected inside the {cams[i].width}x{cams[i].height} render"
            )

    gt_path = folder / GROUNDTRUTH
    gt = _read_json(gt_path)
    if not isinstance(gt, dict) or not isinstance(gt.get("annotations"), list):
        raise InputError(f"{gt_path}: expected a COCO object with an 'annotations' list")
    for key in ("categories", "images"):
        if not isinstance(gt.get(key) or [], list) or not all(isinstance(e, dict) for e in gt.get(key) or []):
            raise InputError(f"{gt_path}: {key}: expected a list of objects")
    annotation_ids = []
    for j, a in enumerate(gt["annotations"]):
        try:
            if not isinstance(a, dict) or any(
                isinstance(a.get(k), bool) for k in ("image_id", "category_id")
            ):
                raise TypeError
            annotation_ids.append((int(a["image_id"]), int(a["category_id"])))
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"{gt_path}: annotations[{j}]: expected an object with integer image_id and category_id and "
                f"a segmentation, got {json.dumps(a)[:60]}"
            ) from None
    cat_names = {}
    for c in gt.get("categories", []) or []:
        try:
            cat_names[int(c["id"])] = str(c.get("name", f"level_{int(c['id'])}"))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{gt_path}: categories: expected entries with an integer 'id'") from None
    sizes = {}
    for im in gt.get("images", []) or []:
        try:
            sizes[int(im["id"])] = (int(im["height"]), int(im["width"]))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{gt_path}: images: expected entries with integer id, width, height") from None

    levels_raw = info.get("levels")
    if levels_raw is None:
        level_ids = sorted({ci for _, ci in annotation_ids})
    else:
        if not isinstance(levels_raw, list):
            raise InputError(f"{info_path}: levels: expected a list of category ids or names")
        by_name = {n: i for i, n in cat_names.items()}
        level_ids = []
        for lv in levels_raw:
            if isinstance(lv, str) and lv in by_name:
                level_ids.append(by_name[lv])
            else:
                try:
                    level_ids.append(int(lv))
                except (TypeError, ValueError):
                    raise InputError(
                        f"{info_path}: levels: {lv!r} is neither a category id nor a category name of {gt_path.name}"
                    ) from None
    names = [cat_names.get(i, f"level_{i}") for i in level_ids]

    merged: dict[tuple[int, int], np.ndarray] = {}
    for j, a in enumerate(gt["annotations"]):
        where = f"{gt_path}: annotations[{j}].segmentation"
        try:
            vi, ci = annotation_ids[j]
            seg = a["segmentation"]
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"{gt_path}: annotations[{j}]: expected integer image_id, category_id and a segmentation"
            ) from None
        if not 0 <= vi < v:
            raise InputError(
                f"{gt_path}: annotations[{j}].image_id = {vi}: expected a view index in [0, {v})"
            )
        h, w = sizes.get(vi, (cams[vi].height, cams[vi].width))
        if (h, w) != (cams[vi].height, cams[vi].width):
            raise InputError(
                f"{gt_path}: image {vi} is {w}x{h}, but {CAMERA_PATH} renders {cams[vi].width}x{cams[vi].height}"
            )
        m = decode_segmentation(seg, h, w, where)
        key = (vi, ci)
        merged[key] = merged[key] | m if key in merged else m

    qs = QuerySet(root=folder, cameras=cams, clicks=clicks, levels=names)
    for lid, name in zip(level_ids, names):
        qs.masks[name] = [merged.get((vi, lid)) for vi in range(v)]
    qs.all_masks = [[m for (vi, _), m in sorted(merged.items()) if vi == view] for view in range(v)]
    if not any(m is not None for ms in qs.masks.values() for m in ms):
        raise InputError(f"{gt_path}: no masks for the levels {names} of {info_path.name}")
    return qs


def read_query_sets(
    root: str | os.PathLike, colmap_from_garfield: np.ndarray | None = None
) -> list[QuerySet]:
    folders = find_query_folders(root)
    if not folders:
        raise InputError(
            f"{root}: expected a GARField query folder ({CAMERA_PATH}, {GROUNDTRUTH}, {EXPERIMENT_INFO}) "
            "or a folder of such folders"
        )
    return [read_query_set(f, colmap_from_garfield) for f in folders]


def write_query_set(
    folder: str | os.PathLike,
    cameras: Sequence,
    clicks: Sequence[Sequence[float]],
    masks: dict[int, Sequence[np.ndarray | None]],
    level_names: dict[int, str],
    colmap_from_garfield: np.ndarray | None = None,
) -> Path:
    """Write one query set in GARField's layout (masks: level id -> per view mask or None)."""
    from h2g_points.utils.io import atomic_write_json

    folder = Path(folder)
    t = np.eye(4) if colmap_from_garfield is None else np.asarray(colmap_from_garfield, dtype=np.float64)
    write_camera_path(folder / CAMERA_PATH, cameras, t)
    images = [
        {
            "id": i,
            "width": int(c.width),
            "height": int(c.height),
            "file_name": getattr(c, "name", f"view_{i}"),
        }
        for i, c in enumerate(cameras)
    ]
    anns = []
    for lid, per_view in masks.items():
        for vi, m in enumerate(per_view):
            if m is None or not np.any(m):
                continue
            seg = rle_encode(m)
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": vi,
                    "category_id": int(lid),
                    "segmentation": seg,
                    "area": int(np.count_nonzero(m)),
                    "iscrowd": 0,
                }
            )
    cats = [{"id": int(k), "name": str(n)} for k, n in sorted(level_names.items())]
    atomic_write_json(
        folder / GROUNDTRUTH, {"images": images, "annotations": anns, "categories": cats}, indent=None
    )
    atomic_write_json(
        folder / EXPERIMENT_INFO,
        {"click_position": [[float(x), float(y)] for x, y in clicks], "levels": [int(k) for k in masks]},
    )
    atomic_write_json(folder / TRANSFORM, {"colmap_from_garfield": t.tolist()})
    return folder
