"""Time ``sfm`` on the tumbler photos and compare its poses with the shipped COLMAP model.

    python -m tools.bench_sfm [--repeats 1] [--matcher exhaustive] [--max-side 1600]
        [--work /tmp/bench_sfm] [--no-write]

Prints JSON and writes the "sfm" section of BENCHMARKS.md. Pose errors are computed after aligning the
recovered cameras to the shipped ones with a similarity transform, two ways: pycolmap's
``compare_reconstructions`` (robust alignment of the projection centres, the COLMAP tool) and the
least-squares alignment of :func:`h2g_points.scene.sfm.pose_errors` (centres and camera axes).
Centre errors are relative to the scene size (largest distance of a shipped camera centre from
their mean). Timings are medians over the repeats; teammates share the 2 cores, so they vary.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TUMBLER = REPO.parent / "shared" / "data" / "tumbler"


def colmap_compare(estimated_sparse: Path, reference_sparse: Path, size: float) -> dict:
    import numpy as np
    import pycolmap

    est = pycolmap.Reconstruction(str(estimated_sparse))
    ref = pycolmap.Reconstruction(str(reference_sparse))
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        res = pycolmap.compare_reconstructions(est, ref, alignment_error="proj_center")
    finally:
        pycolmap.logging.minloglevel = old
    if res is None:
        return {"aligned": False}
    rot = np.array([e.rotation_error_deg for e in res["errors"]])
    pos = np.array([e.proj_center_error for e in res["errors"]]) / size
    return {
        "aligned": True,
        "num_images": len(rot),
        "rotation_deg_median": float(np.median(rot)),
        "rotation_deg_max": float(rot.max()),
        "center_rel_median": float(np.median(pos)),
        "center_rel_max": float(pos.max()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--matcher", default="exhaustive", choices=["exhaustive", "sequential"])
    ap.add_argument("--max-side", type=int, default=1600)
    ap.add_argument("--work", default="/tmp/bench_sfm")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")

    from h2g_points.scene import load_scene
    from h2g_points.scene.sfm import pose_errors, reconstruct
    from tools.benchmarks_md import machine_line, update_section

    if not (TUMBLER / "sparse" / "0").exists():
        print(f"the tumbler scene is not at {TUMBLER}", file=sys.stderr)
        return 1
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    out = work / "scene"
    runs = []
    for _ in range(args.repeats):
        if out.exists():
            shutil.rmtree(out)
        res = reconstruct(
            TUMBLER / "images", out, matcher=args.matcher, max_side=args.max_side, overwrite=True
        )
        runs.append(res)
    ref = load_scene(TUMBLER)
    est = load_scene(out)
    ls = pose_errors(
        {v.name: v.cam_from_world for v in est.views}, {v.name: v.cam_from_world for v in ref.views}
    )
    ls.pop("per_image")
    robust = colmap_compare(out / "sparse" / "0", TUMBLER / "sparse" / "0", ls["scene_size"])
    steps = ("extract", "match", "map", "undistort", "total")
    timing = {k: statistics.median(r.timings[k] for r in runs) for k in steps}
    last = runs[-1]
    result = {
        "bench": "sfm",
        "scene": "tumbler",
        "photos": last.num_photos,
        "registered": len(last.registered),
        "points3D": last.num_points,
        "matcher": args.matcher,
        "max_side": args.max_side,
        "repeats": args.repeats,
        "seconds_median": timing,
        "pose_errors_least_squares": ls,
        "pose_errors_colmap_robust": robust,
        "machine": machine_line(),
    }
    print(json.dumps(result, indent=2))
    if not args.no_write:
        cmd = (
            f"`python -m tools.bench_sfm --repeats {args.repeats} --matcher {args.matcher} "
            f"--max-side {args.max_side}`"
        )
        md = [
            "## sfm (photos -> COLMAP scene) on the tumbler photos",
            "",
            f"Command: {cmd}  ",
            f"Machine: {machine_line()}  ",
            f"Median of {args.repeats} run(s); teammates share the cores, so times vary.",
            "",
            f"Registered {len(last.registered)}/{last.num_photos} photos, {last.num_points} points "
            f"(shipped model: {len(ref.views)} images, {len(ref.points)} points).",
            "",
            "| step | seconds |",
            "|---|---|",
            *[f"| {k} | {timing[k]:.1f} |" for k in steps],
            "",
            "Poses against the shipped model, up to a similarity transform (centre errors relative to the "
            f"scene size {ls['scene_size']:.3f}):",
            "",
            "| alignment | rotation median (deg) | rotation max (deg) | centre median | centre max |",
            "|---|---|---|---|---|",
            f"| least squares, centres + axes | {ls['rotation_deg_median']:.2f} | {ls['rotation_deg_max']:.2f} | "
            f"{ls['center_rel_median']:.2%} | {ls['center_rel_max']:.2%} |",
        ]
        if robust.get("aligned"):
            md.append(
                f"| pycolmap compare_reconstructions (robust, centres) | {robust['rotation_deg_median']:.2f} | "
                f"{robust['rotation_deg_max']:.2f} | {robust['center_rel_median']:.2%} | "
                f"{robust['center_rel_max']:.2%} |"
            )
        update_section("sfm", "\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
