"""Time ``make_synthetic_scene`` for the demo size and the presets' defaults, and measure what the
scenes hold (sparse points, track lengths, nodes, label agreement of projected points, oracle damage).

    python -m tools.bench_synth [--repeats 3] [--work /tmp/bench_synth] [--no-write]

Prints JSON and writes the "synth" section of BENCHMARKS.md. Wall and CPU times are medians over the
repeats; teammates share the 2 cores, so wall times vary with their load (CPU time much less).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

CASES = [
    ("demo: tabletop 24 views 320x240", dict(preset="tabletop", views=24, size=(320, 240))),
    ("tabletop defaults", dict(preset="tabletop")),
    ("cluttered defaults", dict(preset="cluttered")),
]


def scene_stats(scene: Path) -> dict:
    """Agreement of projected sparse points with the label maps, and the oracle proposals' damage."""
    import cv2
    import numpy as np
    import pycolmap

    from h2g_points.scene.synth_oracle import OracleDamage, ground_truth_masks

    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    gt = np.load(scene / "gt" / "point_labels.npz")
    row = {int(i): r for r, i in enumerate(gt["point3D_ids"])}
    K = rec.cameras[1].calibration_matrix()
    agree, total, best = np.zeros(3), 0, []
    for im in rec.images.values():
        stem = Path(im.name).stem
        labs = [
            cv2.imread(str(scene / "gt" / "masks" / stem / f"level_{k}.png"), cv2.IMREAD_UNCHANGED)
            for k in range(3)
        ]
        pids = [p.point3D_id for p in im.points2D if p.has_point3D()]
        rows = np.array([row[p] for p in pids])
        T = im.cam_from_world().matrix()
        x = gt["xyz"][rows].astype(np.float64) @ T[:, :3].T + T[:, 3]
        uv = np.floor((x @ K.T)[:, :2] / x[:, 2:]).astype(int)
        for k in range(3):
            agree[k] += (labs[k][uv[:, 1], uv[:, 0]] == gt["labels"][rows, k]).sum()
        total += len(rows)
        g, _, _ = ground_truth_masks(labs, OracleDamage().min_area)
        with np.load(scene / "gt" / "oracle_proposals" / f"{stem}.npz") as f:
            props = f["masks"]
        gf = g.reshape(len(g), -1).astype(np.float32)
        pf = props.reshape(len(props), -1).astype(np.float32)
        inter = gf @ pf.T
        union = gf.sum(1)[:, None] + pf.sum(1)[None] - inter
        best.append((inter / np.maximum(union, 1)).max(axis=1))
    best = np.concatenate(best)
    return {
        "label_agreement_per_level": [round(float(a / total), 4) for a in agree],
        "oracle_best_iou_median": round(float(np.median(best)), 4),
        "oracle_frac_iou_gt_0.5": round(float((best > 0.5).mean()), 4),
        "oracle_frac_exact": round(float((best == 1.0).mean()), 4),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--work", default="/tmp/bench_synth")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")
    from h2g_points.scene.synth import make_synthetic_scene
    from tools.benchmarks_md import machine_line, update_section

    work = Path(args.work)
    results = []
    for label, kw in CASES:
        walls, cpus, summary = [], [], None
        for r in range(args.repeats):
            d = work / f"{kw['preset']}_{r}"
            if d.exists():
                shutil.rmtree(d)
            t0, c0 = time.perf_counter(), time.process_time()
            summary = make_synthetic_scene(d, seed=0, **kw)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        res = {
            "case": label,
            "views": summary.views,
            "size": f"{summary.width}x{summary.height}",
            "wall_s_median": round(statistics.median(walls), 2),
            "cpu_s_median": round(statistics.median(cpus), 2),
            "wall_s_all": [round(w, 2) for w in walls],
            "points": summary.points,
            "mean_track_length": round(summary.mean_track_length, 2),
            "nodes_per_level": summary.nodes_per_level,
            "oracle_proposals": summary.proposals,
            **scene_stats(d),
        }
        results.append(res)
        print(json.dumps(res), flush=True)
    shutil.rmtree(work, ignore_errors=True)
    if not args.no_write:
        lines = [
            "## synth: synthetic scenes with ground truth",
            "",
            f"`python -m tools.bench_synth --repeats {args.repeats}` on {machine_line()}, "
            f"{time.strftime('%Y-%m-%d')}. Seed 0; medians over {args.repeats} runs; wall time varies with "
            "teammates' load on the shared cores, CPU time (this process, all threads) much less.",
            "",
            "| case | views | size | wall s | CPU s | points | mean track | nodes (group/object/part) | "
            "projected-point label agreement (L0/L1/L2) | oracle: median best IoU, IoU>0.5, exact |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in results:
            lines.append(
                f"| {r['case']} | {r['views']} | {r['size']} | {r['wall_s_median']} | {r['cpu_s_median']} | "
                f"{r['points']} | {r['mean_track_length']} | {'/'.join(map(str, r['nodes_per_level']))} | "
                f"{' / '.join(f'{a:.3f}' for a in r['label_agreement_per_level'])} | "
                f"{r['oracle_best_iou_median']:.3f}, {r['oracle_frac_iou_gt_0.5']:.3f}, {r['oracle_frac_exact']:.3f} |"
            )
        update_section("synth", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
