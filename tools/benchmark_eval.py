"""Speed of the evaluation protocols on a planted view (prints JSON, writes the 'eval' section of
BENCHMARKS.md).

    python -m tools.benchmark_eval [--size 800x600] [--dim 256] [--repeats 3] [--no-write]

The view is a [H, W, D] tangent map with a planted three-level hierarchy (4 coarse quadrants, each
split into 2 medium halves, each into 2 fine halves: 28 groups), features 1.0 / 0.3 / 0.08 apart plus
noise, in a random D-dimensional basis. Timed: one 3D Completeness query (3 views, 2 levels, 1000
thresholds, including the affinity maps), candidate generation (recursive HDBSCAN over the paper's
27 epsilons with the default pixel subsample), and the budgeted recall (10 budgets x 100 seeds).
Each is repeated and the median taken; teammates share the 2 cores, so single runs vary.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np


def planted_view(h: int, w: int, dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.normal(size=(dim, min(dim, 28))))
    basis = basis.T  # [28, D] orthonormal rows
    yy, xx = np.mgrid[:h, :w]
    coarse = (yy >= h // 2) * 2 + (xx >= w // 2)  # 0..3
    x_in = np.where(xx >= w // 2, xx - w // 2, xx)
    y_in = np.where(yy >= h // 2, yy - h // 2, yy)
    medium = coarse * 2 + (x_in >= w // 4)  # 0..7
    fine = medium * 2 + (y_in >= h // 4)  # 0..15
    feat = 1.0 * basis[coarse] + 0.3 * basis[4 + medium] + 0.08 * basis[12 + fine]
    feat += 0.01 * rng.normal(size=feat.shape)
    groups = (
        [coarse == k for k in range(4)] + [medium == k for k in range(8)] + [fine == k for k in range(16)]
    )
    return feat.astype(np.float32), {"coarse": coarse, "medium": medium, "fine": fine}, groups


def main() -> int:
    from h2g_points.config import Config
    from h2g_points.eval.completeness import affinity_map, completeness, threshold_grid
    from h2g_points.eval.recall import group_recall, view_candidates
    from tools.benchmarks_md import machine_line, update_section

    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="800x600")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    ec = Config().eval
    feat, levels, groups = planted_view(h, w, args.dim)
    views = [feat, planted_view(h, w, args.dim, seed=1)[0], planted_view(h, w, args.dim, seed=2)[0]]
    click = [w // 8 + 0.5, h // 8 + 0.5]  # inside fine group 0
    t = threshold_grid(ec.thresholds, ec.max_threshold)
    gt = {
        name: [levels[name] == levels[name][int(click[1]), int(click[0])] for _ in views]
        for name in ("coarse", "fine")
    }

    load_start = os.getloadavg()[0]
    comp_times, cand_times, budget_times = [], [], []
    comp = cands = rec = None
    for r in range(args.repeats):
        t0 = time.perf_counter()
        maps = [affinity_map(v, click) for v in views]
        comp = completeness(maps, gt, t)
        comp_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        cands = view_candidates(
            feat,
            ec.eps_schedule,
            min_size=ec.min_size,
            max_nodes=ec.max_candidates,
            max_points=ec.max_cluster_points,
            seed=r,
        )
        cand_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        rec = group_recall(cands, groups, ec.budgets, ec.budget_seeds, n_pixels=h * w).summary(ec.auc_budgets)
        budget_times.append(time.perf_counter() - t0)

    result = {
        "size": f"{w}x{h}",
        "dim": args.dim,
        "repeats": args.repeats,
        "completeness_s": statistics.median(comp_times),
        "candidates_s": statistics.median(cand_times),
        "recall_budgets_s": statistics.median(budget_times),
        "candidates": len(cands),
        "planted_groups": len(groups),
        "native_miou": rec["native"]["miou"],
        "native_r75": rec["native"]["r@0.75"],
        "completeness_view_wise": comp.view_wise_mean,
        "load_average": [round(load_start, 1), round(os.getloadavg()[0], 1)],
        "machine": machine_line(),
    }
    print(json.dumps(result, indent=2))
    if not args.no_write:
        md = (
            "## Evaluation protocols (planted view)\n\n"
            f"`python -m tools.benchmark_eval --size {args.size} --dim {args.dim} --repeats {args.repeats}`"
            f" - {machine_line()}\n\n"
            f"Median of {args.repeats} runs on a shared 2-core machine (teammates' jobs disturb single runs; "
            f"1-minute load average {result['load_average'][0]} at the start, {result['load_average'][1]} at the end).\n\n"
            "| step | seconds |\n|---|---|\n"
            f"| 3D Completeness: 3 views x 2 levels x {ec.thresholds} thresholds (with affinity maps) "
            f"| {result['completeness_s']:.2f} |\n"
            f"| group-recall candidates: recursive HDBSCAN, {len(ec.eps_schedule)} epsilons, "
            f"subsample {ec.max_cluster_points} px per leaf | {result['candidates_s']:.1f} |\n"
            f"| budgeted recall: {len(ec.budgets)} budgets x {ec.budget_seeds} seeds | {result['recall_budgets_s']:.2f} |\n\n"
            f"{w}x{h} view, D = {args.dim}: {len(cands)} candidates for {len(groups)} planted groups, "
            f"native mIoU {rec['native']['miou']:.3f}, R@0.75 {rec['native']['r@0.75']:.3f}; "
            f"completeness (view-wise) {comp.view_wise_mean:.3f}.\n"
        )
        update_section("eval", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
