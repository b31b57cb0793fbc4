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
  run.json                      {"scene": ..., "work": ...}
  export/points_levels.ply, export/level_<k>.ply, export/hierarchy.json, export/features.npz
  renders/<image_stem>/level_<k>.png, renders/<image_stem>/overlay_level_<k>.png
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

    def bind_scene(self, scene_dir: str | os.PathLike) -> None:
        """Record which scene this work folder belongs to (checked by later stages)."""
        from h2g_points.utils.io import atomic_write_json

        scene_dir = str(Path(scene_dir).resolve())
        if self.scene_json.exists():
            old = json.loads(self.scene_json.read_text()).get("scene")
            if old and old != scene_dir:
                raise InputError(
                    f"--work {self.root}: this work folder belongs to scene {old}, not {scene_dir}; use another folder"
                )
        atomic_write_json(self.scene_json, {"scene": scene_dir})

    def scene_dir(self) -> Path:
        if not self.scene_json.exists():
            raise InputError(
                f"{self.root}: not a work folder (no scene.json); run 'h2g-points supervise' or 'train' first"
            )
        return Path(json.loads(self.scene_json.read_text())["scene"])

    def update_meta(self, **entries) -> None:
        """Merge ``entries`` into meta.json (versions, timings, ...)."""
        from h2g_points.utils.io import atomic_write_json

        meta = json.loads(self.meta_file.read_text()) if self.meta_file.exists() else {}
        for k, v in entries.items():
            if isinstance(v, dict) and isinstance(meta.get(k), dict):
                meta[k].update(v)
            else:
                meta[k] = v
        atomic_write_json(self.meta_file, meta)


@dataclass(frozen=True)
class OutDir:
    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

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
    def renders_dir(self) -> Path:
        return self.root / "renders"

    def render_label(self, image_stem: str, k: int) -> Path:
        return self.renders_dir / image_stem / f"level_{k}.png"

    def render_overlay(self, image_stem: str, k: int) -> Path:
        return self.renders_dir / image_stem / f"overlay_level_{k}.png"

    @property
    def metrics_json(self) -> Path:
        return self.root / "metrics.json"

    @property
    def metrics_md(self) -> Path:
        return self.root / "metrics.md"

    @property
    def report(self) -> Path:
        return self.root / "report.md"

    def bind(self, scene_dir: str | os.PathLike, work_dir: str | os.PathLike) -> None:
        from h2g_points.utils.io import atomic_write_json

        atomic_write_json(
            self.run_json, {"scene": str(Path(scene_dir).resolve()), "work": str(Path(work_dir).resolve())}
        )

    def read_binding(self) -> tuple[Path, Path]:
        """(scene_dir, work_dir) of this output folder."""
        if not self.run_json.exists():
            raise InputError(
                f"{self.root}: not an output folder (no run.json); run 'h2g-points export' first"
            )
        data = json.loads(self.run_json.read_text())
        return Path(data["scene"]), Path(data["work"])
