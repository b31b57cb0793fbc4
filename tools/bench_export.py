"""Time ``export`` (features -> tree of groups -> PLY files) on a planted work folder.

    python -m tools.bench_export                 # 10^5 splats, D=256, writes BENCHMARKS.md "export"
    python -m tools.bench_export --n 20000 --no-write

The work folder has splats with planted 3-level tangent features (4 x 4 x 4 groups, 2 % noise
splats, h2g_points.export.synthetic). Every setting runs ``--repeats`` times; medians are reported
(the machine is shared, so single runs are disturbed by other jobs). Quality is the adjusted Rand
index of each level's labels against the planted groups (noise splats excluded). The PCA effect is
also shown on single HDBSCAN fits of one node's subset, since a full export without PCA at D=256
takes many minutes (HDBSCAN falls back to Prim's algorithm above 60 dimensions).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tools.benchmarks_md import machine_line, update_section


def ari(a, b) -> float:
    from sklearn.metrics import adjusted_rand_score

    return float(adjusted_rand_score(a, b))


def run_export(work: Path, out: Path, gt, **settings) -> dict:
    from h2g_points.config import Config
    from h2g_points.export.pipeline import export_work

    cfg = Config()
    for k, v in settings.items():
        setattr(cfg.export, k, v)
    t, c = time.perf_counter(), time.process_time()
    res = export_work(work, out, cfg)
    total, cpu = time.perf_counter() - t, time.process_time() - c
    clean = gt.labels[:, 0] >= 0
    return {
        "total_s": total,
        "cpu_s": cpu,
        **{f"{k}_s": v for k, v in res.seconds.items()},
        "nodes": res.tree.num_nodes,
        "hdbscan_fits": res.tree.n_hdbscan,
        "groups_per_level": [int(len(np.unique(res.labels[:, k]))) for k in range(res.labels.shape[1])],
        "ari_per_level": [round(ari(gt.labels[clean, k], res.labels[clean, k]), 4) for k in range(3)],
    }


def fit_time(x: np.ndarray, dim: int) -> float:
    """Seconds of one HDBSCAN fit as the export runs it (PCA to ``dim`` first, 0: none): the export
    with a sweep of a single epsilon fits the root once."""
    from h2g_points.config.export import ExportConfig
    from h2g_points.export.hierarchy import build_hierarchy

    cfg = ExportConfig(pca_dim=dim, eps_coarse=[], eps_schedule=[0.5], max_cluster_points=max(len(x), 60))
    t = time.perf_counter()
    tree = build_hierarchy(x, cfg, show_progress=False)
    seconds = time.perf_counter() - t
    assert tree.n_hdbscan == 1, tree.n_hdbscan
    return seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--fit-points", type=int, default=5000, help="subset size of the single-fit PCA comparison"
    )
    ap.add_argument("--no-write", action="store_true", help="print JSON only, leave BENCHMARKS.md alone")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")

    from h2g_points.export.synthetic import planted_work

    cases = [
        ("default (pca_dim=32, max_cluster_points=20000)", {}),
        ("pca_dim=16", {"pca_dim": 16}),
        ("pca_dim=64", {"pca_dim": 64}),
        ("max_cluster_points=5000", {"max_cluster_points": 5000}),
    ]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        gt = planted_work(tmp / "work", n=args.n, dim=args.dim, scene_dir=tmp / "scene", branching=(4, 4, 4))
        for name, settings in cases:
            runs = [run_export(tmp / "work", tmp / f"out{i}", gt, **settings) for i in range(args.repeats)]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k.endswith("_s")}
            results[name] = {
                "settings": settings,
                "runs_total_s": [round(r["total_s"], 2) for r in runs],
                "min_total_s": round(min(r["total_s"] for r in runs), 2),
                **{k: round(v, 2) for k, v in med.items()},
                **{k: runs[0][k] for k in ("nodes", "hdbscan_fits", "groups_per_level", "ari_per_level")},
            }
            print(name, json.dumps(results[name]), file=sys.stderr)
        sub = gt.tangent[np.random.default_rng(0).choice(args.n, min(args.fit_points, args.n), replace=False)]
        fits = {}
        for dim in (0, 64, 32, 16, 8):
            times = [fit_time(sub, dim) for _ in range(args.repeats)]
            fits[f"D={args.dim}" if dim == 0 else f"pca {dim}"] = round(statistics.median(times), 3)
        print("fits", json.dumps(fits), file=sys.stderr)

    report = {
        "n": args.n,
        "dim": args.dim,
        "repeats": args.repeats,
        "export": results,
        "single_fit_s": {"points": min(args.fit_points, args.n), **fits},
        "machine": machine_line(),
        "load_average": os.getloadavg(),
    }
    print(json.dumps(report, indent=2))
    if not args.no_write:
        cmd = f"python -m tools.bench_export --n {args.n} --dim {args.dim} --repeats {args.repeats}"
        lines = [
            "## export",
            "",
            f"`{cmd}`  ",
            f"{machine_line()}; load average at the end {', '.join(f'{v:.1f}' for v in os.getloadavg())} "
            "(a shared machine: medians of the repeats; other jobs ran at the same time).",
            "",
            f"`export_work` on {args.n} splats with D={args.dim} planted tangent features "
            "(4 x 4 x 4 groups, 2 % noise). Seconds: median and least wall-clock total of the repeats (the "
            "least is the least disturbed by other jobs; runs of one setting varied up to 4x here), median "
            "CPU time of the process (all threads), median hierarchy and file-writing parts; "
            "ARI of each level against the planted groups.",
            "",
            "| setting | total s (median) | total s (min) | CPU s | hierarchy s | write s | runs (total s) | nodes | HDBSCAN fits | groups per level | ARI per level |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in results.items():
            lines.append(
                f"| {name} | {r['total_s']} | {r['min_total_s']} | {r['cpu_s']} | {r['hierarchy_s']} | {r['write_s']} | {r['runs_total_s']} | "
                f"{r['nodes']} | {r['hdbscan_fits']} | {r['groups_per_level']} | {r['ari_per_level']} |"
            )
        lines += [
            "",
            f"PCA before HDBSCAN, one fit of {min(args.fit_points, args.n)} splats (median seconds; without PCA "
            f"HDBSCAN uses Prim's algorithm above 60 dimensions):",
            "",
            "| features | " + " | ".join(fits) + " |",
            "|---|" + "---|" * len(fits),
            "| seconds | " + " | ".join(str(v) for v in fits.values()) + " |",
        ]
        update_section("export", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
