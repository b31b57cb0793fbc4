"""The export and the label renders as units: written into a staging folder beside the final one,
swapped in by renames at the end (:func:`h2g_points.utils.io.swap_in`), and described by a manifest
that every reader checks, so that a killed or failed run leaves the old unit or the new one, never a
mix, and a file from another run is named.

``OUT/export/manifest.json``::

    {"format": "h2g_points export 1", "content_id": ID, "levels": L, "level_names": [...],
     "num_splats": N, "files": {"points_levels.ply": BYTES, "level_0.ply": BYTES, ...},
     "splats": SPLATS_ID, "features": FEATURES_ID, "fingerprint": {...}}

``content_id`` is a hash of the labels, the tree and the level names. ``hierarchy.json`` (key
``content_id``), ``features.npz`` (array ``content_id``), every PLY file (header comment
``content_id ID``) and ``OUT/run.json`` (key ``export``) carry it. ``splats`` and ``features`` are
the ids of the work folder's ``splats.npz`` and ``features.npz`` it was made from (render-levels
and eval refuse an export whose splats or features have changed since); ``fingerprint`` holds the
export settings and inputs (``h2g-points run`` reuses an export whose fingerprint is unchanged).

``OUT/renders/manifest.json``::

    {"format": "h2g_points renders 1", "export": CONTENT_ID, "fingerprint": {...},
     "views": {STEM: {"level_0.png": BYTES, ...}, ...}}

A rerun of render-levels reuses the views rendered from the same export with the same settings.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.layout import OutDir, WorkDir, read_state_json
from h2g_points.utils.fingerprint import Fingerprint, flatten, scene_inputs
from h2g_points.utils.io import (
    array_digest,
    atomic_write_json,
    link_or_copy,
    read_npz,
    remove_stale_tmp,
    settings_hash,
    staging_dir,
    swap_in,
)

EXPORT_FORMAT = "h2g_points export 1"
RENDERS_FORMAT = "h2g_points renders 1"
_UNIT_FILE = re.compile(r"^(points_levels\.ply|level_\d+\.ply|hierarchy\.json|features\.npz|config\.yaml)$")


def _again(o: OutDir) -> str:
    return f"run 'h2g-points export WORK --out {o.root}' again"


# ----------------------------------------------------------------------------------------------
# ids of the export's inputs


def npz_digest(path: str | os.PathLike, skip: tuple[str, ...] = ("fingerprint",)) -> str:
    """A content id of an .npz file: its arrays by name (``skip`` left out)."""
    path = Path(path)
    try:
        data = read_npz(path)
        names = sorted(n for n in data if n not in skip)
        return array_digest(np.array(names), *(data[n] for n in names))
    except Exception as exc:  # a damaged file
        raise InputError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None


def stored_string(path: Path, name: str) -> str | None:
    """A string array ``name`` of an .npz file (None when absent or unreadable)."""
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
            return str(data[name]) if name in data.files else None
    except Exception:
        return None


def check_features_splats(features_file: Path, splats_file: Path, splats) -> None:
    """An error when ``features.npz`` was trained on other splats than ``splats`` (the colour stage
    was retrained after the grouping stage). Files without ``splats_id`` (older) are not checked."""
    trained_on = stored_string(features_file, "splats_id")
    if trained_on is not None and trained_on != splats.digest():
        raise InputError(
            f"{features_file}: trained on other splats than {splats_file} (the colour stage changed "
            "after the grouping stage); run 'h2g-points train' again"
        )


def supervision_id(work: WorkDir) -> str:
    from h2g_points.supervision.pipeline import cached_hash

    files = sorted(work.supervision_dir.glob("*.npz")) if work.supervision_dir.is_dir() else []
    return settings_hash([[p.name, cached_hash(p)] for p in files])


def export_fingerprint(work: WorkDir, cfg, ids: dict | None = None) -> Fingerprint:
    """What an export depends on: the export settings, the seed, the splats, the features and the
    supervision files (the level rule 'supervision' reads their forests). ``ids``: the splats' and
    features' ids when already known."""
    from h2g_points.config import to_dict
    from h2g_points.splats import Splats

    ids = dict(ids or {})
    if "splats" not in ids:
        ids["splats"] = Splats.load(work.splats_file).digest()
    if "features" not in ids:
        ids["features"] = npz_digest(work.features_file)
    settings = flatten({"seed": cfg.seed, "export": to_dict(cfg.export)})
    inputs = {"splats": ids["splats"], "features": ids["features"], "supervision": supervision_id(work)}
    return Fingerprint("export", settings, inputs)


def content_id(labels: np.ndarray, leaf: np.ndarray, parent: np.ndarray, names: list[str]) -> str:
    return array_digest(labels, leaf, parent, np.array(list(names)))


# ----------------------------------------------------------------------------------------------
# writing


class ExportStage(OutDir):
    """An :class:`OutDir` whose ``export_dir`` is a staging folder beside ``OUT/export``: the export
    writes its files here with the usual names, then :meth:`commit` swaps the folder in."""

    def __init__(self, out: OutDir | str | os.PathLike):
        super().__init__(out.root if isinstance(out, OutDir) else Path(out))
        object.__setattr__(self, "final", OutDir(self.root))
        object.__setattr__(self, "staging", staging_dir(self.root / "export", "new"))
        remove_stale_tmp(self.root)  # run.json's of killed runs

    @property
    def export_dir(self) -> Path:
        return self.staging

    def commit(self, manifest: dict, scene_dir, work_dir) -> OutDir:
        """Write the manifest (with every file's size), swap the folder in, and bind run.json."""
        files = {p.name: p.stat().st_size for p in sorted(self.staging.iterdir()) if p.is_file()}
        manifest = {"format": EXPORT_FORMAT, **manifest, "files": files}
        atomic_write_json(self.staging / "manifest.json", manifest)
        swap_in(self.staging, self.final.export_dir)
        self.final.bind(scene_dir, work_dir, export=manifest["content_id"])
        return self.final

    def discard(self) -> None:
        """Remove the staging folder (after a failure; nothing of it reaches OUT/export)."""
        if self.staging.exists():
            shutil.rmtree(self.staging, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# reading


def read_export_manifest(out: str | os.PathLike) -> dict:
    """Check that the files of ``OUT/export`` are one export and return its manifest.

    An error names the file that does not belong: missing, of another size than the manifest says,
    a level file beyond the manifest's levels, or run.json naming another export."""
    o = OutDir(out)
    if not o.export_dir.is_dir():
        raise InputError(f"{o.export_dir}: missing; run 'h2g-points export WORK --out {o.root}' first")
    path = o.export_manifest
    if not path.exists():
        raise InputError(
            f"{path}: missing, so the files of {o.export_dir} may come from different runs "
            f"(an interrupted or older export); {_again(o)}"
        )
    m = read_state_json(path, _again(o))
    if (
        not isinstance(m, dict)
        or m.get("format") != EXPORT_FORMAT
        or not isinstance(m.get("files"), dict)
        or not isinstance(m.get("content_id"), str)
        or not isinstance(m.get("levels"), int)
    ):
        raise InputError(f"{path}: not an export manifest ('{EXPORT_FORMAT}'); {_again(o)}")
    for name, size in m["files"].items():
        p = o.export_dir / name
        if not p.is_file():
            raise InputError(f"{p}: missing from the export that {path} describes; {_again(o)}")
        if p.stat().st_size != size:
            raise InputError(
                f"{p}: {p.stat().st_size} bytes, {path} says {size}: the file belongs to another run; {_again(o)}"
            )
    for p in sorted(o.export_dir.iterdir()):
        if p.name not in m["files"] and _UNIT_FILE.match(p.name):
            raise InputError(
                f"{p}: not part of the export that {path} describes ({m['levels']} levels); "
                f"remove it or {_again(o)}"
            )
    run = o.read_run_json()  # without an 'export' key (older, or bound by hand) it is not compared
    if run.get("export", m["content_id"]) != m["content_id"]:
        raise InputError(
            f"{o.run_json}: names export {run.get('export')}, {path} holds {m['content_id']} "
            f"(an export was interrupted); {_again(o)}"
        )
    return m


def check_content_id(path: Path, found: str | None, manifest: dict, out: OutDir) -> None:
    if found != manifest["content_id"]:
        raise InputError(
            f"{path}: content id {found}, but {out.export_manifest} says {manifest['content_id']}: "
            f"the file belongs to another export; {_again(out)}"
        )


def ply_content_id(path: Path) -> str | None:
    """The ``content_id`` comment of a PLY header (read alone, not the vertices)."""
    try:
        with open(path, "rb") as f:
            for _ in range(200):
                line = f.readline()
                if not line or line.strip() == b"end_header":
                    break
                if line.startswith(b"comment content_id "):
                    return line.split()[2].decode("ascii", "replace")
    except OSError:
        return None
    return None


def check_export_inputs(manifest: dict, work: WorkDir, out: OutDir, features: bool = False) -> None:
    """An error when the work folder's splats (and with ``features`` its features) are not the ones
    the export was made from: the colour or grouping stage was retrained after the export."""
    from h2g_points.splats import Splats

    if "splats" in manifest and Splats.load(work.splats_file).digest() != manifest["splats"]:
        raise InputError(
            f"{work.splats_file}: not the splats that {out.export_dir} was made from (the colour stage was "
            f"trained again since); {_again(out)}"
        )
    if features and "features" in manifest and npz_digest(work.features_file) != manifest["features"]:
        raise InputError(
            f"{work.features_file}: not the features that {out.export_dir} was made from (the grouping "
            f"stage was trained again since); {_again(out)}"
        )


def export_is_current(out: OutDir, fp: Fingerprint) -> bool:
    """True when ``OUT/export`` is a whole export made with fingerprint ``fp``."""
    try:
        m = read_export_manifest(out)
    except InputError:
        return False
    return fp.same(Fingerprint.from_dict(m.get("fingerprint")))


# ----------------------------------------------------------------------------------------------
# renders


def render_fingerprint(cfg, export_id: str, scene) -> Fingerprint:
    from h2g_points.config import to_dict

    e = to_dict(cfg.export)
    settings = flatten(
        {
            "scene": to_dict(cfg.scene),
            "export": {k: e[k] for k in ("render_top_k", "render_min_alpha", "overlay_opacity") if k in e},
        }
    )
    return Fingerprint("renders", settings, {"export": export_id, **scene_inputs(scene)})


def read_renders_manifest(out: OutDir) -> dict | None:
    """The renders manifest (None when absent or unreadable: nothing is reused)."""
    path = out.renders_manifest
    if not path.exists():
        return None
    try:
        m = read_state_json(path, "")
    except InputError:
        return None
    if not isinstance(m, dict) or m.get("format") != RENDERS_FORMAT or not isinstance(m.get("views"), dict):
        return None
    return m


def reusable_views(out: OutDir, fp: Fingerprint) -> dict:
    """stem -> files of the views in ``OUT/renders`` rendered with fingerprint ``fp`` whose files are
    all there with their sizes."""
    m = read_renders_manifest(out)
    if m is None or not fp.same(Fingerprint.from_dict(m.get("fingerprint"))):
        return {}
    ok = {}
    for stem, files in m["views"].items():
        folder = out.renders_dir / stem
        if isinstance(files, dict) and all(
            (folder / n).is_file() and (folder / n).stat().st_size == s for n, s in files.items()
        ):
            ok[stem] = files
    return ok


class RendersStage:
    """``OUT/renders`` rebuilt in a staging folder: reused views are hard-linked in, new ones written,
    then :meth:`commit` swaps it in with its manifest."""

    def __init__(self, out: OutDir):
        self.out = out
        self.staging = staging_dir(out.renders_dir, "new")
        remove_stale_tmp(out.renders_dir)
        self.views: dict[str, dict] = {}

    def label(self, stem: str, k: int) -> Path:
        return self.staging / stem / f"level_{k}.png"

    def overlay(self, stem: str, k: int) -> Path:
        return self.staging / stem / f"overlay_level_{k}.png"

    def reuse(self, stem: str, files: dict) -> None:
        for name in files:
            link_or_copy(self.out.renders_dir / stem / name, self.staging / stem / name)
        self.views[stem] = dict(files)

    def done(self, stem: str) -> None:
        folder = self.staging / stem
        self.views[stem] = {p.name: p.stat().st_size for p in sorted(folder.iterdir()) if p.is_file()}

    def commit(self, fp: Fingerprint) -> None:
        doc = {
            "format": RENDERS_FORMAT,
            "export": fp.inputs.get("export"),
            "fingerprint": fp.to_dict(),
            "views": self.views,
        }
        atomic_write_json(self.staging / "manifest.json", doc)
        swap_in(self.staging, self.out.renders_dir)

    def discard(self) -> None:
        if self.staging.exists():
            shutil.rmtree(self.staging, ignore_errors=True)
