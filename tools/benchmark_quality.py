"""Quality of the method against its ablations, the Euclidean variant and a 2D-only reference, on
synthetic scenes with a ground-truth hierarchy (issue 8; the paper's Tables 1-4).

    python -m tools.benchmark_quality --presets tabletop cluttered --seeds 0 1 2 \
        --proposals builtin oracle --root /tmp/h2g_quality

For every (preset, seed) a synthetic scene is generated and the colour stage runs once; for every
proposal source the supervision runs once; for every variant the grouping stage, the export and the
evaluation (3D Completeness, group recall, 3D point metrics) run in their own folder. Everything is
cached under --root: rerunning reuses finished runs (a run is finished when its metrics.json exists).

Variants: ``full`` (the method), ``no_angle`` (no leaf angle term), ``no_root`` (no root term, the
paper's "w/o coarse"), ``no_compact``, ``no_lca``, ``euclidean`` (unit-sphere features with a
contrastive loss on the same supervision), and ``2d`` — the 2D-only reference of the paper's "SAM"
rows: per query view and level the best single proposal mask that contains the click (an oracle
choice, so view-wise only), and for group recall every proposal of the view as a candidate.

Prints one JSON document (every run's summary and the aggregates) and writes the tables, mean and
spread (population standard deviation) over seeds, into the "quality" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS = {
    "full": [],
    "no_angle": ["loss.use_leaf=false"],
    "no_root": ["loss.use_root=false"],
    "no_compact": ["loss.use_compact=false"],
    "no_lca": ["loss.use_lca=false"],
    "euclidean": ["grouping.variant=euclidean"],
}
LEVELS = ("group", "object", "part")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def summarise(m: dict) -> dict:
    """The figures the tables show, from one metrics.json."""
    out: dict = {}
    comp = m.get("completeness") or {}
    for name, v in (comp.get("levels") or {}).items():
        out[f"V_{name}"] = v["view_wise"]
        out[f"L_{name}"] = v["level_wise"]
        out[f"CTR_{name}"] = v["ctr"]
    for k in ("view_wise_mean", "level_wise_mean", "ctr_mean"):
        if k in comp:
            out[k] = comp[k]
    rec = m.get("group_recall") or {}
    if rec.get("native"):
        out["candidates"] = rec["candidates_per_view"]
        for k, v in rec["native"].items():
            out[f"native_{k}"] = v
        for budget, vals in (rec.get("auc") or {}).items():
            for k, v in vals.items():
                out[f"auc{budget}_{k}"] = v
    pts = m.get("points") or {}
    for name, v in (pts.get("levels") or {}).items():
        out[f"P_{name}"] = v["miou_same_level"]
    if "miou_same_level" in pts:
        out["P_mean"] = pts["miou_same_level"]
    if pts.get("miou_any") is not None:
        out["P_any_mean"] = pts["miou_any"]
    for k, v in (pts.get("exported_groups") or {}).items():
        out[f"groups_{k}"] = v
    return out


def root_consistency(scene_dir: Path, supervision_dir: Path) -> dict:
    """How well the 2D supervision's root groups agree with the ground truth, per GT level.

    Every leaf takes the majority GT node under it; over all pairs of labelled leaves of a view,
    ``root_precision`` is the fraction of same-root pairs that lie in one GT node (what the root term
    pulls together and should), ``root_recall`` the fraction of same-GT-node pairs that share a root.
    Means over views.
    """
    from h2g_points.eval.synthetic import read_label_map

    out: dict = {}
    for k, level in enumerate(LEVELS[:2]):
        prec, rec = [], []
        for f in sorted(Path(supervision_dir).glob("*.npz")):
            d = np.load(f)
            leaves, roots = d["leaf_labels"], d["roots"]
            gt = read_label_map(scene_dir / "gt", f.stem, k, leaves.shape)
            n = roots.size
            flat = leaves.ravel()
            sel = flat >= 0
            pairs, counts = np.unique(np.stack([flat[sel], gt.ravel()[sel]]), axis=1, return_counts=True)
            major = np.zeros(n, np.int64)  # 0: no GT node
            best = np.zeros(n, np.int64)
            for (leaf, node), c in zip(pairs.T, counts):
                if c > best[leaf]:
                    best[leaf], major[leaf] = c, node
            i, j = np.triu_indices(n, 1)
            keep = (major[i] > 0) & (major[j] > 0)
            i, j = i[keep], j[keep]
            same_root, same_gt = roots[i] == roots[j], major[i] == major[j]
            if same_root.any():
                prec.append((same_root & same_gt).sum() / same_root.sum())
            if same_gt.any():
                rec.append((same_root & same_gt).sum() / same_gt.sum())
        out[f"root_precision_{level}"] = float(np.mean(prec)) if prec else float("nan")
        out[f"root_recall_{level}"] = float(np.mean(rec)) if rec else float("nan")
    return out


def reference_2d(scene_dir: Path, method_metrics: dict, cfg) -> dict:
    """The 2D-only reference on the same queries and views as ``method_metrics`` (a method run)."""
    from h2g_points.eval.completeness import iou_curve  # noqa: F401  (protocol module)
    from h2g_points.eval.recall import group_recall, pool_recall
    from h2g_points.eval.synthetic import read_hierarchy, view_groups, view_label_maps
    from h2g_points.scene import load_scene
    from h2g_points.supervision.proposals import image_proposals

    gt_dir = scene_dir / "gt"
    names = [str(n) for n in read_hierarchy(gt_dir)["levels"]]
    scene = load_scene(scene_dir, cfg.scene)
    by_name = {v.name: v for v in scene.views}
    gt_labels = np.load(gt_dir / "point_labels.npz")["labels"]
    cache: dict[str, np.ndarray] = {}

    def proposals(view) -> np.ndarray:
        if view.name not in cache:
            cache[view.name] = image_proposals(
                view.image, cfg.supervision, stem=view.stem, scene_dir=scene_dir
            ).masks()
        return cache[view.name]

    def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # a [M,H,W], b [H,W]
        inter = (a & b).reshape(len(a), -1).sum(1)
        union = (a | b).reshape(len(a), -1).sum(1)
        return inter / np.maximum(union, 1)

    per_level: dict[str, list[float]] = {n: [] for n in names}
    comp = method_metrics.get("completeness") or {}
    for q in comp.get("per_query", []):
        for vname, (x, y) in zip(q["views"], q["clicks"]):
            view = by_name[vname]
            maps = view_label_maps(gt_dir, view.stem, len(names), (view.height, view.width))
            col, row = min(int(x), view.width - 1), min(int(y), view.height - 1)
            props = proposals(view)
            hit = props[:, row, col] if len(props) else np.zeros(0, bool)
            for k, name in enumerate(names):
                node = int(gt_labels[q["point"], k])
                if node <= 0:
                    continue
                gt = maps[k] == node
                best = float(iou(props[hit], gt).max()) if hit.any() else 0.0
                per_level[name].append(best)
    out: dict = {}
    vals = []
    for name in names:
        if per_level[name]:
            out[f"V_{name}"] = float(np.mean(per_level[name]))
            vals.append(out[f"V_{name}"])
    if vals:
        out["view_wise_mean"] = float(np.mean(vals))
    ec = cfg.eval
    recalls = []
    for vname in method_metrics.get("views", []):
        view = by_name[vname]
        maps = view_label_maps(gt_dir, view.stem, len(names), (view.height, view.width))
        groups = [m for _, _, m in view_groups(maps, ec.min_gt_pixels)]
        if groups:
            cands = list(proposals(view))
            recalls.append(
                group_recall(
                    cands,
                    groups,
                    ec.budgets,
                    ec.budget_seeds,
                    base_seed=ec.base_seed,
                    n_pixels=view.width * view.height,
                )
            )
    if recalls:
        rec = pool_recall(recalls).summary(ec.auc_budgets)
        out["candidates"] = rec["candidates_per_view"]
        for k, v in rec["native"].items():
            out[f"native_{k}"] = v
        for budget, vals_ in rec["auc"].items():
            for k, v in vals_.items():
                out[f"auc{budget}_{k}"] = v
    return out


def run_one(args, preset: str, seed: int) -> list[dict]:
    from h2g_points.config import load_config
    from h2g_points.eval.pipeline import evaluate
    from h2g_points.export.pipeline import export_work
    from h2g_points.layout import WorkDir
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision.pipeline import supervise_scene
    from h2g_points.train.pipeline import train

    base = args.root / f"{preset}_s{seed}"
    scene = base / "scene"
    common = [f"seed={seed}", *args.set]
    if not (scene / "gt" / "synth.json").exists():
        if scene.exists():
            shutil.rmtree(scene)
        log(f"[{preset} s{seed}] synth")
        make_synthetic_scene(scene, preset=preset, seed=seed, views=args.views, size=args.size)
    colour = WorkDir(base / "colour")
    cfg0 = load_config(args.config, common)
    if not colour.splats_file.exists():
        log(f"[{preset} s{seed}] colour stage")
        train(scene, colour.root, cfg0, stage="colour")
    rows = []
    for prop in args.proposals:
        cfg_p = load_config(args.config, [*common, f"supervision.proposals={prop}"])
        sup = WorkDir(base / prop / "supervision_work")
        if not sup.splats_file.exists():  # the supervision sees the fitted splats (issue 13), as in `run`
            sup.colour_dir.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(colour.splats_file, sup.splats_file)
        supervise_scene(scene, sup.root, cfg_p)
        rows.append(
            {
                "preset": preset,
                "seed": seed,
                "proposals": prop,
                "variant": "supervision",
                **root_consistency(scene, sup.supervision_dir),
            }
        )
        full_metrics = None
        for variant in args.variants:
            if variant == "2d":
                continue
            out = base / prop / variant
            mfile = out / "metrics.json"
            if not mfile.exists():
                log(f"[{preset} s{seed} {prop} {variant}] train + export + eval")
                cfg = load_config(args.config, [*common, f"supervision.proposals={prop}", *VARIANTS[variant]])
                work = WorkDir(out / "work")
                work.root.mkdir(parents=True, exist_ok=True)
                if not (work.root / "supervision").exists():
                    (work.root / "supervision").symlink_to(sup.supervision_dir.resolve())
                work.colour_dir.mkdir(exist_ok=True)
                shutil.copyfile(colour.splats_file, work.splats_file)
                t0 = time.perf_counter()
                rep = train(scene, work.root, cfg, stage="grouping")
                export_work(work.root, out, cfg)
                evaluate(out, scene / "gt", cfg)
                meta = {"train_s": rep["grouping"]["seconds"], "total_s": time.perf_counter() - t0}
                (out / "bench.json").write_text(json.dumps(meta))
            m = json.loads(mfile.read_text())
            if variant == "full":
                full_metrics = m
            rows.append(
                {"preset": preset, "seed": seed, "proposals": prop, "variant": variant, **summarise(m)}
            )
        if "2d" in args.variants:
            if full_metrics is None:
                raise SystemExit("the 2d reference needs the 'full' variant (same queries and views)")
            f2d = base / prop / "2d.json"
            if not f2d.exists():
                log(f"[{preset} s{seed} {prop} 2d] reference")
                f2d.write_text(json.dumps(reference_2d(scene, full_metrics, cfg_p)))
            rows.append(
                {
                    "preset": preset,
                    "seed": seed,
                    "proposals": prop,
                    "variant": "2d",
                    **json.loads(f2d.read_text()),
                }
            )
    return rows


def aggregate(rows: list[dict]) -> dict:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["preset"], r["proposals"], r["variant"]), []).append(r)
    agg = {}
    for key, rs in groups.items():
        metrics = sorted({k for r in rs for k in r if k not in ("preset", "seed", "proposals", "variant")})
        agg[key] = {
            k: (
                float(np.mean([r[k] for r in rs if k in r])),
                float(np.std([r[k] for r in rs if k in r])),
                sum(k in r for r in rs),
            )
            for k in metrics
        }
    return agg


def _cell(agg, key, metric) -> str:
    v = agg.get(key, {}).get(metric)
    if v is None:
        return "–"
    mean, std, n = v
    return f"{mean:.3f} ± {std:.3f}" if n > 1 else f"{mean:.3f}"


def tables(agg: dict, args) -> str:
    order = [v for v in ("2d", "euclidean", "full") if v in args.variants]
    ablations = [v for v in ("full", "no_angle", "no_root", "no_compact", "no_lca") if v in args.variants]
    lines = []
    variants = [
        v
        for v in ("full", "euclidean", "2d", "no_angle", "no_root", "no_compact", "no_lca")
        if v in args.variants
    ]
    cols = [(p, q) for p in args.presets for q in args.proposals]
    for title, metric in (
        ("3D Completeness, view-wise mean over levels", "view_wise_mean"),
        ("group recall, native mIoU", "native_miou"),
        ("3D point mIoU (exported groups vs GT groups, same level)", "P_mean"),
        ("3D point mIoU, best exported group of any level (what the group tree holds)", "P_any_mean"),
    ):
        lines += [
            f"Overview: {title} (mean ± std over seeds):",
            "",
            "| variant | " + " | ".join(f"{p} {q}" for p, q in cols) + " |",
            "|---|" + "---|" * len(cols),
        ]
        for v in variants:
            lines.append(f"| {v} | " + " | ".join(_cell(agg, (p, q, v), metric) for p, q in cols) + " |")
        lines.append("")
    lines += [
        "2D supervision against the ground truth: of the leaf pairs one root group holds, the fraction "
        "inside one GT node (root precision), and of the leaf pairs inside one GT node, the fraction "
        "sharing a root (root recall); the root term pulls the first kind together:",
        "",
        "| preset | proposals | root precision (group) | root recall (group) | root precision (object) | root recall (object) |",
        "|---|---|---|---|---|---|",
    ]
    for p, q in cols:
        k = (p, q, "supervision")
        cells = [
            _cell(agg, k, f"root_{m}_{lev}") for lev in ("group", "object") for m in ("precision", "recall")
        ]
        lines.append(f"| {p} | {q} | " + " | ".join(cells) + " |")
    lines.append("")
    for preset in args.presets:
        for prop in args.proposals:
            n = agg.get((preset, prop, "full"), {}).get("view_wise_mean", (0, 0, 0))[2]
            lines += [f"### {preset}, {prop} proposals ({n} seeds: mean ± std)", ""]
            lines += [
                "3D Completeness, view-wise (V) and level-wise (L) (paper Table 1):",
                "",
                "| variant | group V | group L | object V | object L | part V | part L | mean V | mean L |",
                "|---|---|---|---|---|---|---|---|---|",
            ]
            for v in order:
                k = (preset, prop, v)
                cells = [_cell(agg, k, f"{s}_{lev}") for lev in LEVELS for s in ("V", "L")]
                lines.append(
                    f"| {v} | "
                    + " | ".join(cells)
                    + f" | {_cell(agg, k, 'view_wise_mean')} | {_cell(agg, k, 'level_wise_mean')} |"
                )
            lines += [
                "",
                "Cross-view threshold retention (Table 2):",
                "",
                "| variant | group | object | part | mean |",
                "|---|---|---|---|---|",
            ]
            for v in [x for x in order if x != "2d"]:
                k = (preset, prop, v)
                lines.append(
                    f"| {v} | "
                    + " | ".join(_cell(agg, k, f"CTR_{lev}") for lev in LEVELS)
                    + f" | {_cell(agg, k, 'ctr_mean')} |"
                )
            lines += [
                "",
                "Group recall (Table 3):",
                "",
                "| variant | candidates/view | mIoU | R@0.50 | R@0.75 | AUC500 mIoU | AUC2000 mIoU |",
                "|---|---|---|---|---|---|---|",
            ]
            for v in order:
                k = (preset, prop, v)
                lines.append(
                    f"| {v} | {_cell(agg, k, 'candidates')} | {_cell(agg, k, 'native_miou')} | {_cell(agg, k, 'native_r@0.50')} | "
                    f"{_cell(agg, k, 'native_r@0.75')} | {_cell(agg, k, 'auc500_miou')} | {_cell(agg, k, 'auc2000_miou')} |"
                )
            lines += [
                "",
                "Ablations, 3D Completeness view-wise (Table 4) and 3D point mIoU:",
                "",
                "| variant | group | object | part | mean | 3D points group | object | part | mean |",
                "|---|---|---|---|---|---|---|---|---|",
            ]
            for v in ablations + (["euclidean"] if "euclidean" in args.variants else []):
                k = (preset, prop, v)
                lines.append(
                    f"| {v} | "
                    + " | ".join(_cell(agg, k, f"V_{lev}") for lev in LEVELS)
                    + f" | {_cell(agg, k, 'view_wise_mean')} | "
                    + " | ".join(_cell(agg, k, f"P_{lev}") for lev in LEVELS)
                    + f" | {_cell(agg, k, 'P_mean')} |"
                )
            lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tabletop", "cluttered"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--proposals", nargs="+", default=["builtin", "oracle"])
    ap.add_argument(
        "--variants",
        nargs="+",
        default=["full", "no_angle", "no_root", "no_compact", "no_lca", "euclidean", "2d"],
    )
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 192))
    ap.add_argument("--config", default="bench_quality", help="config preset or file of every run")
    ap.add_argument("--set", action="append", default=[], help="extra config override (repeatable)")
    ap.add_argument("--root", type=Path, default=Path("/tmp/h2g_quality"))
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md")
    ap.add_argument(
        "--only-finished",
        action="store_true",
        help="tables from the finished (preset, seed) runs under --root only; start nothing new",
    )
    args = ap.parse_args()
    bad = [v for v in args.variants if v not in VARIANTS and v != "2d"]
    if bad:
        ap.error(f"unknown variants {bad}; choose from {list(VARIANTS) + ['2d']}")
    os.environ.setdefault("H2G_PROGRESS", "0")
    t0 = time.perf_counter()
    rows = []
    for preset in args.presets:
        for seed in args.seeds:
            if args.only_finished and not all(
                (args.root / f"{preset}_s{seed}" / prop / v / "metrics.json").exists()
                for prop in args.proposals
                for v in args.variants
                if v != "2d"
            ):
                log(f"[{preset} s{seed}] not finished: left out (--only-finished)")
                continue
            rows += run_one(args, preset, seed)
    agg = aggregate(rows)
    doc = {
        "rows": rows,
        "aggregate": {"|".join(k): v for k, v in agg.items()},
        "seconds": time.perf_counter() - t0,
    }
    print(json.dumps(doc, indent=1))
    if not args.no_write:
        from tools.benchmarks_md import machine_line, update_section

        cmd = "python -m tools.benchmark_quality " + shlex.join(sys.argv[1:])
        md = [
            "## Quality on synthetic scenes (method, ablations, Euclidean variant, 2D reference)",
            "",
            f"`{cmd}` on {machine_line()}, {time.strftime('%Y-%m-%d')}.",
            f"Scenes: {args.views} views at {args.size[0]}x{args.size[1]} per preset and seed; config `{args.config}` "
            f"{' '.join(args.set)}. Levels: group (coarsest), object, part. '2d' is the best single proposal "
            "mask per query view (an oracle choice: view-wise only) and all proposals as recall candidates.",
            "",
            "Seeds in the tables: "
            + "; ".join(f"{p} {sorted({r['seed'] for r in rows if r['preset'] == p})}" for p in args.presets)
            + f". Time of this invocation: {doc['seconds']:.0f} s (cached runs are reused; every run's own "
            "time is in its bench.json).",
            "",
            tables(agg, args),
        ]
        update_section("quality", "\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
