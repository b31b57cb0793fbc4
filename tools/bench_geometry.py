"""Speed of the supervision's geometric cues (issue 13): CPU seconds of one thread.

    python -m tools.bench_geometry --scene /tmp/dtu37_scene --work /tmp/dtu37_run/work

``--work`` is a work folder whose colour stage has run (``WORK/colour/splats.npz``). Measured with
``time.process_time`` in one process with one thread (torch, OpenMP, OpenCV), so that a shared
machine's load does not count:

- per image (the first ``--images`` views): the supervision with the image-only cues
  (``supervision.geometry=false``) and with the geometry (rendering the view's depth, normals and 3D
  segments at the working size, then the supervision), each with and without the preview picture;
  the issue's budget is 1.5 s per 800x600 image;
- the 3D segmentation of the scene's splats, and of a cloud of 10^5 splats made from them (each
  splat copied with a small jitter until there are 10^5; the budget: 30 s).

Prints one JSON document; ``--write`` puts a table into the "geometry" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path


def cpu(fn, *a, **k):
    t0 = time.process_time()
    out = fn(*a, **k)
    return time.process_time() - t0, out


def grown(splats, n: int, seed: int = 0):
    """``splats`` copied with a jitter of a tenth of their scale until there are ``n``."""
    import numpy as np
    import torch

    from h2g_points.splats import Splats

    rng = np.random.default_rng(seed)
    reps = int(np.ceil(n / len(splats)))
    idx = np.tile(np.arange(len(splats)), reps)[:n]
    jitter = rng.normal(size=(n, 3)) * 0.1 * splats.scales.numpy()[idx].min(axis=1, keepdims=True)
    means = splats.means[idx] + torch.from_numpy(jitter.astype(np.float32))
    return Splats(means, splats.quats[idx], splats.scales[idx], splats.opacities[idx], splats.colors[idx])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True, help="a work folder with WORK/colour/splats.npz")
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from h2g_points.config import load_config
    from h2g_points.layout import WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats
    from h2g_points.supervision.build import supervise_image
    from h2g_points.supervision.geometry import working_size
    from h2g_points.supervision.pipeline import SceneGeometry
    from h2g_points.supervision.preview import preview_image
    from h2g_points.supervision.proposals3d import segment_splats

    cfg = load_config(args.config, ["num_threads=1", *args.set])
    scfg = cfg.supervision
    plain = load_config(args.config, ["num_threads=1", *args.set, "supervision.geometry=false"]).supervision
    scene = load_scene(args.scene, cfg.scene)
    work = WorkDir(args.work)
    splats = Splats.load(work.splats_file)
    views = scene.train_views or scene.views

    seg_s, seg = cpu(segment_splats, splats, views, scfg)
    big = grown(splats, 100_000)
    big_s, big_seg = cpu(segment_splats, big, views, scfg)
    geo = SceneGeometry(splats, seg, {"geometry": True})

    rows = {"image_only": [], "image_only_preview": [], "geometry": [], "geometry_preview": [], "render": []}
    for v in scene.views[: args.images]:
        img = v.image
        t, sup = cpu(supervise_image, img, plain, stem=v.stem)
        rows["image_only"].append(t)
        rows["image_only_preview"].append(t + cpu(preview_image, img, sup)[0])
        tr, g = cpu(geo.view, v, scfg)
        t, sup = cpu(supervise_image, img, scfg, stem=v.stem, geometry=g)
        rows["render"].append(tr)
        rows["geometry"].append(tr + t)
        rows["geometry_preview"].append(tr + t + cpu(preview_image, img, sup, g)[0])
    mean = {k: sum(x) / len(x) for k, x in rows.items()}
    v0 = scene.views[0]
    doc = {
        "scene": str(args.scene),
        "image_size": [int(v0.width), int(v0.height)],
        "working_size": list(working_size(int(v0.height), int(v0.width), scfg))[::-1],
        "images": len(rows["geometry"]),
        "cpu_s_per_image": mean,
        "segmentation": {
            "splats": len(splats),
            "cpu_s": seg_s,
            "segments": seg.info["segments"],
            "grown_splats": len(big),
            "grown_cpu_s": big_s,
        },
        "threads": 1,
    }
    print(json.dumps(doc, indent=1))
    if args.write:
        from tools.benchmarks_md import machine_line, update_section

        command = "python -m tools.bench_geometry " + shlex.join(sys.argv[1:])
        w, h = doc["image_size"]
        md = [
            "## Supervision with geometry: speed",
            "",
            f"`{command}` on {machine_line()}, {time.strftime('%Y-%m-%d')}; CPU seconds of one thread "
            "(`time.process_time`), so the machine's load does not count.",
            "",
            f"Per image ({doc['images']} views at {w}x{h}, working size "
            f"{doc['working_size'][0]}x{doc['working_size'][1]}):",
            "",
            "| cues | s / image | with preview |",
            "|---|---|---|",
            f"| image only | {mean['image_only']:.3f} | {mean['image_only_preview']:.3f} |",
            f"| geometry (render {mean['render']:.3f}) | {mean['geometry']:.3f} | {mean['geometry_preview']:.3f} |",
            "",
            f"3D segmentation once per scene: {len(splats)} splats {seg_s:.1f} s; "
            f"{len(big)} splats (the same, copied with jitter) {big_s:.1f} s.",
        ]
        update_section("geometry", "\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
