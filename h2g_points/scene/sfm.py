"""Photos to a COLMAP scene with pycolmap on the CPU: ``h2g-points sfm PHOTOS_DIR SCENE_DIR``.

SIFT extraction, exhaustive or sequential matching, incremental mapping, then undistortion into the
scene layout every later stage reads (see :mod:`h2g_points.scene.colmap`):

    SCENE/images/<name>               undistorted photos (same names as in PHOTOS_DIR)
    SCENE/sparse/0/*.bin              the undistorted model: PINHOLE cameras, poses, sparse points
    SCENE/distorted/sparse/0/*.bin    the model as estimated (camera model of ``camera_model``)
    SCENE/sfm.json                    options, timings, registered and unregistered photos

Everything is built in a hidden temporary folder next to ``SCENE`` and renamed into place at the
end, so an interrupted run never leaves half a scene (nor destroys the one it would replace).
"""

from __future__ import annotations

import glob
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from h2g_points.errors import InputError
from h2g_points.utils.progress import progress

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
"""Photo file types ``sfm`` picks up in PHOTOS_DIR (case-insensitive)."""

MATCHERS = ("exhaustive", "sequential")
_EXTRACT_CHUNK = 4  # photos per extraction call, for progress output
_MATCH_BLOCK = 20  # photos per block of exhaustive matching (one progress step per pair of blocks)


@dataclass
class SfmResult:
    """What :func:`reconstruct` made."""

    scene_dir: Path
    num_photos: int
    registered: list[str]
    unregistered: list[str]
    num_points: int
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per step: extract, match, map, undistort, total."""


def natural_key(name: str):
    """Sort key that puts ``2.jpg`` before ``10.jpg`` (photo order matters to sequential matching)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_photos(photos_dir: Path) -> list[str]:
    """Names (relative to ``photos_dir``, with ``/``) of the photos in it and its sub-folders."""
    names = []
    for root, dirs, files in os.walk(photos_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for f in files:
            if not f.startswith(".") and f.lower().endswith(IMAGE_SUFFIXES):
                names.append((Path(root) / f).relative_to(photos_dir).as_posix())
    return sorted(names, key=natural_key)


def _check_photos(photos_dir: Path, names: list[str]) -> None:
    from PIL import Image, UnidentifiedImageError

    for name in names:
        try:
            with Image.open(photos_dir / name) as im:
                im.verify()
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise InputError(
                f"{photos_dir / name}: expected a readable photo, got a damaged or unknown file ({exc})"
            ) from None


def _camera_model_id(camera_model: str):
    import pycolmap

    members = pycolmap.CameraModelId.__members__
    model = members.get(str(camera_model).upper())
    if model is None or model.name == "INVALID":
        raise InputError(
            f"--camera-model: expected a COLMAP camera model ({', '.join(n for n in members if n != 'INVALID')}), "
            f"got {camera_model!r}"
        )
    cam = pycolmap.Camera.create_from_model_id(1, model, 1.0, 10, 10)
    if not cam.is_perspective():
        raise InputError(
            f"--camera-model: expected a perspective camera model that can be undistorted to PINHOLE, "
            f"got {model.name}"
        )
    return model


def exhaustive_pairs(names: list[str], block: int = _MATCH_BLOCK) -> list[list[tuple[str, str]]]:
    """Every pair of photos, in chunks of one block of photos against another (as COLMAP's
    exhaustive matcher orders them, so that a chunk reads few descriptors)."""
    blocks = [names[i : i + block] for i in range(0, len(names), block)]
    chunks = []
    for a in range(len(blocks)):
        for b in range(a, len(blocks)):
            if a == b:
                pairs = [(x, y) for i, x in enumerate(blocks[a]) for y in blocks[a][i + 1 :]]
            else:
                pairs = [(x, y) for x in blocks[a] for y in blocks[b]]
            if pairs:
                chunks.append(pairs)
    return chunks


def sequential_pairs(names: list[str], overlap: int = 10, chunk: int = 200) -> list[list[tuple[str, str]]]:
    """COLMAP's sequential pairs without loop detection: every photo (in name order) with its next
    ``overlap`` photos and, quadratic overlap, with the photos 2^k further on (k < overlap)."""
    pairs = []
    n = len(names)
    for i in range(n):
        others = set(range(i + 1, min(n, i + 1 + overlap)))
        others |= {i + 2**k for k in range(overlap) if i + 2**k < n}
        pairs += [(names[i], names[j]) for j in sorted(others)]
    return [pairs[i : i + chunk] for i in range(0, len(pairs), chunk)]


class _quiet_colmap:
    """Silence COLMAP's INFO logging (progress bars replace it) unless H2G_DEBUG is set."""

    def __enter__(self):
        import pycolmap

        self.old = pycolmap.logging.minloglevel
        if not os.environ.get("H2G_DEBUG"):
            pycolmap.logging.minloglevel = 1  # warnings and errors only
        return self

    def __exit__(self, *exc):
        import pycolmap

        pycolmap.logging.minloglevel = self.old
        return False


def reconstruct(
    photos_dir: str | os.PathLike,
    scene_dir: str | os.PathLike,
    *,
    matcher: str = "exhaustive",
    max_side: int = 1600,
    camera_model: str = "SIMPLE_RADIAL",
    single_camera: bool = False,
    overwrite: bool = False,
    max_features: int = 8192,
    sequential_overlap: int = 10,
    num_threads: int = -1,
    seed: int = 0,
) -> SfmResult:
    """Reconstruct a COLMAP scene from the photos in ``photos_dir`` and write it to ``scene_dir``.

    ``max_side`` is the longest image side used for feature extraction (the written images keep the
    photos' resolution; :class:`~h2g_points.config.scene.SceneConfig` resizes at load time).
    ``single_camera`` makes all photos share one camera; otherwise COLMAP groups photos of the same
    size and EXIF focal length. The largest model is kept when the mapper finds several.
    """
    import pycolmap

    t_start = time.perf_counter()
    photos_dir = Path(photos_dir)
    scene_dir = Path(scene_dir)
    if matcher not in MATCHERS:
        raise InputError(f"--matcher: expected one of {', '.join(MATCHERS)}, got {matcher!r}")
    if max_side <= 0:
        raise InputError(f"--max-side: expected a positive number of pixels, got {max_side}")
    model_id = _camera_model_id(camera_model)
    if not photos_dir.is_dir():
        raise InputError(f"PHOTOS_DIR {photos_dir}: expected a folder of photos, found no such folder")
    names = list_photos(photos_dir)
    if len(names) < 2:
        raise InputError(
            f"PHOTOS_DIR {photos_dir}: expected at least 2 photos ({'/'.join(IMAGE_SUFFIXES)}), found {len(names)}"
        )
    if scene_dir.resolve() == photos_dir.resolve() or photos_dir.resolve() in scene_dir.resolve().parents:
        raise InputError(f"SCENE_DIR {scene_dir}: expected a folder outside PHOTOS_DIR {photos_dir}")
    if scene_dir.resolve() in photos_dir.resolve().parents:
        raise InputError(
            f"SCENE_DIR {scene_dir}: expected a folder that does not contain PHOTOS_DIR {photos_dir} "
            "(the scene folder is replaced as a whole)"
        )
    if scene_dir.exists() and (not scene_dir.is_dir() or any(scene_dir.iterdir())) and not overwrite:
        raise InputError(
            f"SCENE_DIR {scene_dir}: already exists and is not empty; pass --overwrite to replace it"
        )
    _check_photos(photos_dir, names)
    from h2g_points.utils.io import check_writable

    check_writable(scene_dir.parent, "folder for the scene")  # the scene is made beside it, then moved

    scene_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmp(scene_dir)
    tmp = scene_dir.parent / f".{scene_dir.name}.sfm-{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    timings: dict[str, float] = {}
    try:
        with _quiet_colmap():
            pycolmap.set_random_seed(seed)
            db = tmp / "database.db"
            camera_mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = model_id.name

            # 1. SIFT features (import first so that the camera grouping sees every photo at once)
            t0 = time.perf_counter()
            pycolmap.Database.open(db).close()  # import_images needs the file to exist
            pycolmap.import_images(db, photos_dir, camera_mode=camera_mode, image_names=names, options=reader)
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.max_image_size = int(max_side)
            extraction.num_threads = int(num_threads)
            extraction.use_gpu = False
            extraction.sift.max_num_features = int(max_features)
            with progress(total=len(names), desc="sfm: SIFT features", unit="photo") as bar:
                for i in range(0, len(names), _EXTRACT_CHUNK):
                    chunk = names[i : i + _EXTRACT_CHUNK]
                    pycolmap.extract_features(
                        db,
                        photos_dir,
                        image_names=chunk,
                        camera_mode=camera_mode,
                        reader_options=reader,
                        extraction_options=extraction,
                        device=pycolmap.Device.cpu,
                    )
                    bar.update(len(chunk))
            timings["extract"] = time.perf_counter() - t0

            # 2. matching and geometric verification
            t0 = time.perf_counter()
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = int(num_threads)
            matching.use_gpu = False
            if matcher == "exhaustive":
                chunks = exhaustive_pairs(names)
            else:
                chunks = sequential_pairs(names, sequential_overlap)
            pairs_file = tmp / "pairs.txt"
            with progress(total=sum(map(len, chunks)), desc=f"sfm: {matcher} matching", unit="pair") as bar:
                for chunk in chunks:
                    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in chunk))
                    pairing = pycolmap.ImportedPairingOptions()
                    pairing.match_list_path = str(pairs_file)
                    pairing.block_size = max(len(chunk), 1)
                    pycolmap.match_image_pairs(
                        db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
                    )
                    bar.update(len(chunk))
            timings["match"] = time.perf_counter() - t0

            # 3. incremental mapping
            t0 = time.perf_counter()
            mapping = pycolmap.IncrementalPipelineOptions()
            mapping.num_threads = int(num_threads)
            mapping.random_seed = int(seed)
            mapping.extract_colors = True
            model_root = tmp / "models"
            model_root.mkdir()
            with progress(total=len(names), desc="sfm: registering photos", unit="photo") as bar:

                def next_image():
                    if bar.n < bar.total:
                        bar.update(1)

                models = pycolmap.incremental_mapping(
                    db, photos_dir, model_root, options=mapping, next_image_callback=next_image
                )
                best = max((r.num_reg_images() for r in models.values()), default=0)
                bar.update(max(0, min(best, bar.total) - bar.n))
            timings["map"] = time.perf_counter() - t0
            if not models:
                raise InputError(
                    f"PHOTOS_DIR {photos_dir}: COLMAP could not register any photo pair "
                    f"({len(names)} photos); the photos need more overlap or texture"
                )
            rec = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))

            # 4. undistortion into the scene layout
            t0 = time.perf_counter()
            out = tmp / "scene"
            distorted = out / "distorted" / "sparse" / "0"
            distorted.mkdir(parents=True)
            rec.write_binary(distorted)
            undist = tmp / "undistorted"
            with progress(total=1, desc="sfm: undistorting", unit="step") as bar:
                pycolmap.undistort_images(
                    undist, distorted, photos_dir, output_type="COLMAP", num_threads=int(num_threads)
                )
                bar.update(1)
            (out / "sparse").mkdir()
            os.replace(undist / "images", out / "images")
            os.replace(undist / "sparse", out / "sparse" / "0")
            timings["undistort"] = time.perf_counter() - t0

        registered = sorted((img.name for img in rec.images.values() if img.has_pose), key=natural_key)
        reg_set = set(registered)
        unregistered = [n for n in names if n not in reg_set]
        timings["total"] = time.perf_counter() - t_start
        result = SfmResult(
            scene_dir=scene_dir,
            num_photos=len(names),
            registered=registered,
            unregistered=unregistered,
            num_points=int(rec.num_points3D()),
            timings={k: round(v, 3) for k, v in timings.items()},
        )
        from h2g_points.utils.io import atomic_write_json

        atomic_write_json(
            out / "sfm.json",
            {
                "photos": str(photos_dir.resolve()),
                "options": {
                    "matcher": matcher,
                    "max_side": max_side,
                    "camera_model": model_id.name,
                    "single_camera": single_camera,
                    "max_features": max_features,
                    "sequential_overlap": sequential_overlap,
                    "seed": seed,
                },
                "pycolmap": pycolmap.__version__,
                "num_photos": len(names),
                "num_registered": len(registered),
                "num_points3D": result.num_points,
                "num_models": len(models),
                "unregistered": unregistered,
                "timings_s": result.timings,
            },
        )
        _swap_into_place(out, scene_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(
        f"sfm: registered {len(result.registered)}/{result.num_photos} photos, {result.num_points} points, "
        f"{result.timings['total']:.1f} s -> {scene_dir}",
        file=sys.stderr,
    )
    if result.unregistered:
        shown = ", ".join(result.unregistered[:10]) + (" ..." if len(result.unregistered) > 10 else "")
        print(f"sfm: not registered: {shown}", file=sys.stderr)
    return result


def _remove_stale_tmp(scene_dir: Path) -> None:
    """Remove the temporary folders of earlier runs for ``scene_dir`` that were killed (dead pid)."""
    for p in scene_dir.parent.glob(f".{glob.escape(scene_dir.name)}.sfm-*.tmp"):
        try:
            pid = int(p.name.rsplit(".sfm-", 1)[1][: -len(".tmp")])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except PermissionError:  # alive, someone else's
            pass


def _swap_into_place(new: Path, final: Path) -> None:
    """Rename the finished folder ``new`` to ``final``; an old ``final`` is removed only afterwards."""
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        if final.is_dir():
            os.replace(final, old)
        else:
            final.unlink()
    os.replace(new, final)
    if old is not None and old.exists():
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# comparing recovered poses with reference poses (up to a similarity transform)


def align_similarity(src, tgt):
    """Least-squares similarity ``tgt ~ s * R @ src + t`` (Umeyama) of point sets [M, 3], M >= 3.

    Returns ``(s, R, t)`` with ``R`` a proper rotation.
    """
    import numpy as np

    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InputError(
            f"align_similarity: expected two [M, 3] arrays with M >= 3, got {src.shape} and {tgt.shape}"
        )
    mu_s, mu_t = src.mean(axis=0), tgt.mean(axis=0)
    a, b = src - mu_s, tgt - mu_t
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    t = mu_t - s * R @ mu_s
    return s, R, t


def pose_errors(estimated: dict, reference: dict) -> dict:
    """Errors of ``estimated`` camera poses against ``reference`` ones after aligning the camera
    centres with a similarity transform (both: image name -> cam_from_world float [4, 4]).

    Rotation errors are in degrees (the angle of the relative rotation); centre errors are relative to the scene size, the largest
    distance of a reference camera centre from their mean. The similarity is the least-squares one
    (not robust): one bad pose raises every error a little.
    """
    import numpy as np
    from scipy.spatial.transform import Rotation

    names = sorted(set(estimated) & set(reference), key=natural_key)
    if len(names) < 3:
        raise InputError(f"pose_errors: expected at least 3 images in common, found {len(names)}")

    def centre(T):
        T = np.asarray(T, dtype=np.float64)
        return -T[:3, :3].T @ T[:3, 3]

    c_est = np.stack([centre(estimated[n]) for n in names])
    c_ref = np.stack([centre(reference[n]) for n in names])
    size = float(np.linalg.norm(c_ref - c_ref.mean(axis=0), axis=1).max())
    # a first alignment of the centres gives the scale; the second one also aligns points one
    # tenth of the scene size along every camera axis, so that orientations count as well
    s, R, t = align_similarity(c_est, c_ref)
    arm = 0.1 * size
    ax_est = np.stack([np.asarray(estimated[n], dtype=np.float64)[:3, :3] for n in names])  # rows: axes
    ax_ref = np.stack([np.asarray(reference[n], dtype=np.float64)[:3, :3] for n in names])
    p_est = np.concatenate([c_est[:, None], c_est[:, None] + (arm / s) * ax_est], axis=1).reshape(-1, 3)
    p_ref = np.concatenate([c_ref[:, None], c_ref[:, None] + arm * ax_ref], axis=1).reshape(-1, 3)
    s, R, t = align_similarity(p_est, p_ref)
    c_err = np.linalg.norm((s * c_est @ R.T + t) - c_ref, axis=1) / max(size, 1e-12)
    rot_err = []
    for n in names:
        R_est = np.asarray(estimated[n], dtype=np.float64)[:3, :3] @ R.T  # cam_from_(reference world)
        R_ref = np.asarray(reference[n], dtype=np.float64)[:3, :3]
        rot_err.append(float(np.degrees(Rotation.from_matrix(R_est @ R_ref.T).magnitude())))
    rot_err = np.asarray(rot_err)
    return {
        "num_common": len(names),
        "scale": s,
        "rotation_deg_median": float(np.median(rot_err)),
        "rotation_deg_max": float(rot_err.max()),
        "center_rel_median": float(np.median(c_err)),
        "center_rel_max": float(c_err.max()),
        "scene_size": size,
        "per_image": {
            n: {"rotation_deg": float(r), "center_rel": float(c)} for n, r, c in zip(names, rot_err, c_err)
        },
    }
