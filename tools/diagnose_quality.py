"""Where the hierarchy is lost: the ceiling at every step from the 2D trees to the exported levels.

    python tools/diagnose_quality.py --scene SCENE --work WORK --out OUT          # one finished run
    python tools/diagnose_quality.py --presets tabletop cluttered --seeds 0 1 2 \
        --proposals builtin oracle --root /tmp/h2g_diagnose                        # make and measure runs

For a synthetic scene (``SCENE/gt/``) and a finished run (``WORK``: supervision, splats, grouping
features; ``OUT``: the export), per ground-truth level (group, object, part), the best IoU that each
step of the chain still allows, every ground-truth region counted once per view (2D steps) or once
(3D steps):

1. ``2d_tree``: per training view and GT region, the best IoU of any node of that view's supervision
   forest (a node's mask is the union of its leaves);
2. ``ray_ball``: per held-out view and GT region, the best IoU of a ball around the region's mean
   rendered tangent feature, over every radius (the Completeness query with an oracle centre);
3. ``splat_ball``: the same in 3D over the splats matched to GT points (each splat takes the labels of
   its nearest GT point within 3x the GT points' median spacing) and the per-splat features the export
   clusters (``lifted`` in features.npz when present, with the splats below ``export.min_weight``
   given their clustered neighbours' features as the export gives them their groups;
   ``table_ball``: the trained per-splat vectors);
4. ``tree_node``: the best node of the exported tree (``hierarchy.json``, every node);
5. ``level_any`` / ``level_same``: the best exported group of any named level / of the same level.

``keep`` is the ratio of a step's mean to the step before it. Coverage: per splat, the total top-K
compositing weight it receives over the supervised rays of all training views (the rays the grouping
stage trains on), how many splats get none or little of it, and how far they lie from the GT surface.

Prints one JSON document; ``--write`` puts the tables (mean over the runs) into the "diagnose"
section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

from h2g_points.eval.chain import (  # noqa: F401  (the names experiment scripts use)
    EXTRA,
    STEPS,
    best_ball_iou,
    chain_table,
    match_splats,
    quality_chain,
    step_splats,
    step_tree,
)

diagnose = quality_chain
table = chain_table


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# making runs


def make_run(
    root: Path, preset: str, seed: int, proposals: str, config: str, sets: list[str], views: int, size
):
    """Synthetic scene, colour stage (shared by the proposal sources), supervision, grouping, export."""
    from h2g_points.config import load_config
    from h2g_points.export.pipeline import export_work
    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision import supervise_scene
    from h2g_points.train.pipeline import train

    base = root / f"{preset}_s{seed}"
    scene = base / "scene"
    if not (scene / "gt" / "synth.json").exists():
        if scene.exists():
            shutil.rmtree(scene)
        log(f"[{preset} s{seed}] synth")
        make_synthetic_scene(scene, preset=preset, seed=seed, views=views, size=size)
    common = [f"seed={seed}", *sets]
    colour = WorkDir(base / "colour")
    if not colour.splats_file.exists():
        log(f"[{preset} s{seed}] colour stage")
        train(scene, colour.root, load_config(config, common), stage="colour")
    cfg = load_config(config, [*common, f"supervision.proposals={proposals}"])
    out = OutDir(base / proposals / "out")
    work = WorkDir(base / proposals / "work")
    if not out.hierarchy_json.exists():
        work.colour_dir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(colour.splats_file, work.splats_file)
        log(f"[{preset} s{seed} {proposals}] supervise + grouping + export")
        supervise_scene(scene, work.root, cfg)
        train(scene, work.root, cfg, stage="grouping")
        export_work(work.root, out.root, cfg)
    return scene, work.root, out.root, cfg


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--presets", nargs="+", default=[])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--proposals", nargs="+", default=["builtin", "oracle"])
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 192))
    ap.add_argument("--config", default="bench_quality")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--root", type=Path, default=Path("/tmp/h2g_diagnose"))
    ap.add_argument("--write", action="store_true", help="write the tables into BENCHMARKS.md")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")
    t0 = time.perf_counter()
    results: dict[tuple[str, str], list[dict]] = {}
    if args.scene:
        if not (args.work and args.out):
            ap.error("--scene needs --work and --out")
        r = diagnose(args.scene, args.work, args.out)
        results[("run", "given")] = [r]
    for preset in args.presets:
        for prop in args.proposals:
            for seed in args.seeds:
                scene, work, out, cfg = make_run(
                    args.root, preset, seed, prop, args.config, args.set, args.views, args.size
                )
                log(f"[{preset} s{seed} {prop}] diagnose")
                results.setdefault((preset, prop), []).append(diagnose(scene, work, out, cfg))
    doc = {"|".join(k): v for k, v in results.items()}
    doc["seconds"] = time.perf_counter() - t0
    print(json.dumps(doc, indent=1))
    for (preset, prop), rs in results.items():
        log(f"\n{preset}, {prop} ({len(rs)} runs)\n" + table(rs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
