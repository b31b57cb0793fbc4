"""Where every stage reads and writes: the work folder (``WORK``) and the output folder (``OUT``).

WORK/
  scene.json                    {"scene": absolute scene path}; which scene this work is for
  config.yaml                   the resolved config of the last stage that ran
  meta.json                     versions and timings of each stage
  supervision/<image_stem>.npz  per-image leaf labels and forest (h2g_points.supervision)
  supervision/preview/<image_stem>.png
  colour/checkpoint.pt          stage-1 checkpoint; colour/splats.npz the fitted splats
  grouping/checkpoint.pt        stage-2 checkpoint; grouping/features.npz per-splat features
OUT/
  run.json                      {"scene": ..., "work": ..., "export": content id of export/}
  export/points_levels.ply, export/level_<k>.ply, export/hierarchy.json, export/features.npz,
  export/config.yaml, export/manifest.json (written as a unit: h2g_points.export.manifest)
  renders/<image_stem>/level_<k>.png, renders/<image_stem>/overlay_level_<k>.png, renders/manifest.json
  metrics.json, metrics.md, report.md
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from h2g_points.errors import InputError


@dataclass(frozen=True)
class WorkDir:
    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

    def __fspath__(self) -> str:  # a folder object stands for its path (Path(out), open(...), ...)
        return str(self.root)

    @property
    def scene_json(self) -> Path:
        return self.root / "scene.json"

    @property
    def config_file(self) -> Path:
        return self.root / "config.yaml"

    @property
    def meta_file(self) -> Path:
        return self.root / "meta.json"

    @property
    def supervision_dir(self) -> Path:
        return self.root / "supervision"

    def supervision_file(self, image_stem: str) -> Path:
        return self.supervision_dir / f"{image_stem}.npz"

    @property
    def preview_dir(self) -> Path:
        return self.supervision_dir / "preview"

    @property
    def colour_dir(self) -> Path:
        return self.root / "colour"

    @property
    def colour_checkpoint(self) -> Path:
        return self.colour_dir / "checkpoint.pt"

    @property
    def splats_file(self) -> Path:
        return self.colour_dir / "splats.npz"

    @property
    def grouping_dir(self) -> Path:
        return self.root / "grouping"

    @property
    def grouping_checkpoint(self) -> Path:
        return self.grouping_dir / "checkpoint.pt"

    @property
    def features_file(self) -> Path:
        return self.grouping_dir / "features.npz"

    def _scene_json(self) -> str | None:
        """The scene named by scene.json (None when there is no scene.json)."""
        if not self.scene_json.exists():
            return None
        data = read_state_json(
            self.scene_json,
            "delete it (or use another work folder) and run 'h2g-points supervise' or 'train' again",
        )
        scene = data.get("scene") if isinstance(data, dict) else None
        if not isinstance(scene, str) or not scene:
            raise InputError(
                f'{self.scene_json}: damaged, expected {{"scene": PATH}}; delete it (or use another '
                "work folder) and run 'h2g-points supervise' or 'train' again"
            )
        return scene

    def check_scene(self, scene_dir: str | os.PathLike) -> None:
        """An error if this work folder belongs to another scene (writes nothing)."""
        scene_dir = str(Path(scene_dir).resolve())
        old = self._scene_json()
        if old and old != scene_dir:
            raise InputError(
                f"--work {self.root}: this work folder belongs to scene {old}, not {scene_dir}; use another folder"
            )

    def bind_scene(self, scene_dir: str | os.PathLike) -> None:
        """Record which scene this work folder belongs to (checked by later stages)."""
        from h2g_points.utils.io import atomic_write_json

        self.check_scene(scene_dir)
        atomic_write_json(self.scene_json, {"scene": str(Path(scene_dir).resolve())})

    def scene_dir(self) -> Path:
        scene = self._scene_json()
        if scene is None:
            raise InputError(
                f"{self.root}: not a work folder (no scene.json); run 'h2g-points supervise' or 'train' first"
            )
        return Path(scene)

    def read_meta(self) -> dict:
        """meta.json ({} when there is none); a damaged one is an error naming it."""
        if not self.meta_file.exists():
            return {}
        meta = read_state_json(
            self.meta_file, "delete it (it only records versions, timings and finished stages) and rerun"
        )
        if not isinstance(meta, dict):
            raise InputError(f"{self.meta_file}: damaged, expected a JSON object; delete it and rerun")
        return meta

    def update_meta(self, **entries) -> None:
        """Merge ``entries`` into meta.json (versions, timings, ...)."""
        from h2g_points.utils.io import atomic_write_json

        meta = self.read_meta()
        for k, v in entries.items():
            if isinstance(v, dict) and isinstance(meta.get(k), dict):
                meta[k].update(v)
            else:
                meta[k] = v
        atomic_write_json(self.meta_file, meta)


def read_state_json(path: Path, todo: str):
    """A small JSON state file (scene.json, meta.json, run.json); a damaged one is an InputError
    naming it and saying what to do (``todo``)."""
    try:
        text = path.read_text(encoding="utf-8")
        return json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        what = "empty" if not path.stat().st_size else f"not JSON ({type(exc).__name__})"
        raise InputError(f"{path}: damaged, {what}; {todo}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror}); {todo}") from None


@dataclass(frozen=True)
class OutDir:
    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

    def __fspath__(self) -> str:  # a folder object stands for its path (Path(out), open(...), ...)
        return str(self.root)

    @property
    def run_json(self) -> Path:
        return self.root / "run.json"

    @property
    def export_dir(self) -> Path:
        return self.root / "export"

    @property
    def points_levels(self) -> Path:
        return self.export_dir / "points_levels.ply"

    def level_ply(self, k: int) -> Path:
        return self.export_dir / f"level_{k}.ply"

    @property
    def hierarchy_json(self) -> Path:
        return self.export_dir / "hierarchy.json"

    @property
    def features(self) -> Path:
        return self.export_dir / "features.npz"

    @property
    def export_manifest(self) -> Path:
        return self.export_dir / "manifest.json"

    @property
    def renders_dir(self) -> Path:
        return self.root / "renders"

    def render_label(self, image_stem: str, k: int) -> Path:
        return self.renders_dir / image_stem / f"level_{k}.png"

    def render_overlay(self, image_stem: str, k: int) -> Path:
        return self.renders_dir / image_stem / f"overlay_level_{k}.png"

    @property
    def renders_manifest(self) -> Path:
        return self.renders_dir / "manifest.json"

    @property
    def metrics_json(self) -> Path:
        return self.root / "metrics.json"

    @property
    def metrics_md(self) -> Path:
        return self.root / "metrics.md"

    @property
    def report(self) -> Path:
        return self.root / "report.md"

    def bind(
        self, scene_dir: str | os.PathLike, work_dir: str | os.PathLike, export: str | None = None
    ) -> None:
        """Write run.json: the scene and work folder of this output (and the content id of the export
        it names, which readers compare with ``export/manifest.json``)."""
        from h2g_points.utils.io import atomic_write_json

        doc = {"scene": str(Path(scene_dir).resolve()), "work": str(Path(work_dir).resolve())}
        if export is not None:
            doc["export"] = export
        atomic_write_json(self.run_json, doc)

    def read_run_json(self) -> dict:
        if not self.run_json.exists():
            raise InputError(
                f"{self.root}: not an output folder (no run.json); run 'h2g-points export' first"
            )
        todo = f"run 'h2g-points export WORK --out {self.root}' again"
        data = read_state_json(self.run_json, todo)
        if not isinstance(data, dict) or not all(isinstance(data.get(k), str) for k in ("scene", "work")):
            raise InputError(f'{self.run_json}: damaged, expected {{"scene": PATH, "work": PATH}}; {todo}')
        return data

    def read_binding(self) -> tuple[Path, Path]:
        """(scene_dir, work_dir) of this output folder."""
        data = self.read_run_json()
        return Path(data["scene"]), Path(data["work"])
