"""Lift a finished run's trained field again with other lift settings, then export and render it.

    python -m tools.relift_run SRC DST --scene SCENE [--set grouping.lift_weights=rendered ...]
        [--dtu-masks MASKS]

SRC is the output folder of a run (``h2g-points run``: ``SRC/run.json`` names its work folder).
DST gets a work folder that links SRC's colour stage and supervision, a copy of its grouping
stage with the features lifted again under the given settings (:mod:`h2g_points.train.lift`; the
trained table and head are SRC's), and ``DST/export`` and ``DST/renders`` made from them. With
``--dtu-masks`` it also prints :func:`tools.benchmark_dtu.measure` of DST (the DTU figures). Prints
JSON. What a change of the lift does to the exported groups then costs one lift, one export and one
render-levels, not a training (docs/METHOD.md section 3 "Weights of the lift").
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path


def relift(src: Path, dst: Path, scene_dir: Path, sets: list[str]) -> dict:
    import numpy as np

    from h2g_points.config import load_config
    from h2g_points.export.pipeline import export_work
    from h2g_points.export.renders import render_levels
    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats
    from h2g_points.train.field import GroupingField
    from h2g_points.train.lift import lift_to_splats

    _, src_work = OutDir(src).read_binding()
    src_work = Path(src_work)
    if dst.exists():
        shutil.rmtree(dst)
    work = WorkDir(dst / "work")
    work.root.mkdir(parents=True)
    for name in ("colour", "supervision"):
        os.symlink(src_work.resolve() / name, work.root / name)
    for name in ("config.yaml", "meta.json", "scene.json"):
        if (src_work / name).exists():
            shutil.copy(src_work / name, work.root / name)
    shutil.copytree(src_work / "grouping", work.root / "grouping")
    cfg = load_config(work.config_file, sets)
    scene = load_scene(scene_dir, cfg.scene)
    splats = Splats.load(work.splats_file)
    t0 = time.perf_counter()
    field = GroupingField.load_features(work.features_file, table=True)
    lifted = lift_to_splats(field, splats, scene, work, cfg)
    with np.load(work.features_file) as z:
        extra = {k: z[k] for k in ("splats_id", "fingerprint") if k in z.files}
    field.save_features(work.features_file, lifted=lifted, field=cfg.grouping.field, **extra)
    lift_s = time.perf_counter() - t0
    # DST's run.json binds it to its own work folder (export_work writes it)
    export_work(work.root, dst, cfg)
    render_levels(dst, cfg)
    return {"src": str(src), "dst": str(dst), "sets": sets, "lift_s": round(lift_s, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path, help="output folder of a finished run")
    ap.add_argument("dst", type=Path, help="output folder to make (replaced if it exists)")
    ap.add_argument("--scene", type=Path, required=True, help="the run's scene folder")
    ap.add_argument("--set", action="append", default=[], help="config overrides for the lift and export")
    ap.add_argument("--dtu-masks", type=Path, default=None, help="measure DST against these DTU masks")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")
    out = relift(args.src, args.dst, args.scene, args.set)
    if args.dtu_masks is not None:
        from tools.benchmark_dtu import measure

        out["dtu"] = measure(args.dst, args.dtu_masks, 3)
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
