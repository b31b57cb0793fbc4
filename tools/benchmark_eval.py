"""Speed of the evaluation (prints JSON; writes BENCHMARKS.md sections unless --no-write).

Two cases:

``--case garfield`` (default; issue 18's case): ``evaluate`` on six GARField-layout query sets of three
320x240 views each. The scene is the demo's (synthetic tabletop, 32 views at 320x240, seed 0), trained
with the ``--preset`` config (``quick`` by default, a couple of minutes; ``demo`` for the demo's own
training) unless ``--out`` names an output folder that holds its scene in ``OUT/scene`` (what
``h2g-points demo --out OUT`` writes). The six queries are written in GARField's layout
(``write_garfield_annotations``) and every one of their 18 views gets group recall, as
``h2g-points eval OUT --gt ROOT/garfield`` does. Everything is cached under ``--root``.

    python -m tools.benchmark_eval --no-write                       # evaluate() at num_threads = all cores
    python -m tools.benchmark_eval --threads 1 --no-write           # one thread: CPU time is the figure
    python -m tools.benchmark_eval --threads 1 --reference --no-write   # + before/after per view

Timed: the whole ``evaluate`` (wall seconds, and CPU seconds of this process and of the worker
processes that take the views when num_threads > 1; with one thread the CPU time depends less on
other jobs on the machine than the wall time, though a busy sibling core still inflates it).
``--reference`` then renders each recall view once more and times its group-recall candidates twice
on one thread, with the first implementation (``method="reference"``: an ``hdbscan.HDBSCAN`` fit
per leaf) and with the fast one, checks that the candidates are identical, and estimates the first
implementation's whole ``evaluate`` as ``evaluate - fast candidates + reference candidates`` (the
rest did not change).

``--case planted``: one planted [H, W, D] view (4 coarse quadrants, 2 medium halves each, 2 fine halves
each: 28 groups; features 1.0 / 0.3 / 0.08 apart plus noise in a random basis): one 3D Completeness
query (3 views, 2 levels, 1000 thresholds, with the affinity maps), the candidates (27 epsilons, the
default pixel subsample) and the budgeted recall (10 budgets x 100 seeds); median of ``--repeats``.

    python -m tools.benchmark_eval --case planted [--size 800x600] [--dim 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

SCENE = {"preset": "tabletop", "views": 32, "size": (320, 240), "seed": 0}


def _cpu() -> float:
    return time.process_time()  # every thread of this process


def _children_cpu() -> float:
    """CPU seconds of this process's live descendants (the evaluation's worker processes), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
                stats[int(d.name)] = (int(f[1]), (int(f[11]) + int(f[12])) / tick)  # ppid, utime + stime
            except (OSError, IndexError, ValueError):
                continue
    total, todo = 0.0, [os.getpid()]
    while todo:
        parent = todo.pop()
        for pid, (ppid, cpu) in stats.items():
            if ppid == parent:
                total += cpu
                todo.append(pid)
    return total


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


# ----------------------------------------------------------------------------------------------
# the GARField case


def _prepare(args, cfg) -> tuple[Path, Path, dict]:
    """(output folder, GARField annotation folder, what was built) under args.root."""
    from h2g_points.eval.synthetic import write_garfield_annotations

    root = args.root
    root.mkdir(parents=True, exist_ok=True)
    built: dict = {}
    if args.out is not None:
        out = args.out
        scene_dir = out / "scene"
        if not (scene_dir / "gt").is_dir():
            raise SystemExit(f"--out {out}: expected the scene in {scene_dir} (as 'h2g-points demo' writes)")
    else:
        from h2g_points.pipeline import run_all
        from h2g_points.scene.synth import make_synthetic_scene

        out = root / f"out_{args.preset}"
        scene_dir = out / "scene"
        if not (scene_dir / "gt" / "synth.json").exists():
            make_synthetic_scene(
                scene_dir,
                preset=SCENE["preset"],
                seed=SCENE["seed"],
                views=SCENE["views"],
                size=SCENE["size"],
                oracle=True,
                overwrite=True,
            )
        if not (out / "run.json").exists():
            t0 = time.perf_counter()
            run_all(scene_dir, out, cfg, resume=True)
            built["train_s"] = round(time.perf_counter() - t0, 1)
    gt = root / f"garfield_{out.name}_{args.queries}x{args.query_views}"
    if not gt.is_dir():
        folders = write_garfield_annotations(
            scene_dir, gt, queries=args.queries, n_views=args.query_views, seed=cfg.seed
        )
        built["query_sets"] = len(folders)
    return out, gt, built


def _reference_candidates(out: Path, gt: Path, cfg) -> dict:
    """Per recall view: candidates with the reference and the fast implementation on one thread."""
    from threadpoolctl import threadpool_limits

    from h2g_points.eval.garfield import read_query_sets
    from h2g_points.eval.pipeline import default_renderer
    from h2g_points.eval.recall import view_candidates
    from h2g_points.layout import OutDir

    ec = cfg.eval
    _, work = OutDir(out).read_binding()
    render = default_renderer(work, top_k=cfg.grouping.top_k)
    rows, identical = [], True
    for qi, qs in enumerate(read_query_sets(gt)):
        for vi, cam in enumerate(qs.cameras):
            if not qs.all_masks[vi]:
                continue
            tangent = np.asarray(render(cam))
            kw = dict(
                min_size=ec.min_size,
                max_nodes=ec.max_candidates,
                max_points=ec.max_cluster_points,
                seed=ec.base_seed + 1000 * qi + vi,  # the seed evaluate() gives this view
            )
            row = {"query": qi, "view": vi}
            cands = {}
            with threadpool_limits(1):
                for method in ("reference", "fast"):
                    c0 = _cpu()
                    cands[method] = view_candidates(tangent, ec.eps_schedule, method=method, workers=1, **kw)
                    row[f"{method}_cpu_s"] = round(_cpu() - c0, 2)
            same = len(cands["fast"]) == len(cands["reference"]) and all(
                np.array_equal(a, b) for a, b in zip(cands["fast"], cands["reference"])
            )
            identical &= same
            row.update(candidates=len(cands["fast"]), identical=same)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    ref = sum(r["reference_cpu_s"] for r in rows)
    fast = sum(r["fast_cpu_s"] for r in rows)
    return {
        "views": rows,
        "reference_candidates_cpu_s": round(ref, 1),
        "fast_candidates_cpu_s": round(fast, 1),
        "candidates_speedup": round(ref / fast, 2) if fast > 0 else None,
        "identical": identical,
    }


def run_garfield(args) -> dict:
    from h2g_points.config import apply_num_threads, load_config
    from h2g_points.eval.pipeline import evaluate

    overrides = [f"num_threads={args.threads}"] if args.threads is not None else []
    cfg = load_config(args.preset, overrides)
    apply_num_threads(cfg)
    out, gt, built = _prepare(args, cfg)
    load0 = os.getloadavg()
    c0, k0, t0 = _cpu(), _children_cpu(), time.perf_counter()
    m = evaluate(out, gt, cfg)
    wall, cpu, workers_cpu = time.perf_counter() - t0, _cpu() - c0, _children_cpu() - k0
    rec = m["group_recall"] or {}
    result = {
        "case": "garfield",
        "command": f"h2g-points eval {out} --gt {gt} --config {args.preset}"
        + (f" --set num_threads={args.threads}" if args.threads is not None else ""),
        "query_sets": m["completeness"]["queries"],
        "recall_views": rec.get("views"),
        "view_size": "x".join(str(v) for v in SCENE["size"]) if args.out is None else "from --out",
        "candidates_per_view": rec.get("candidates_per_view"),
        "num_threads": cfg.num_threads,
        "evaluate_wall_s": round(wall, 1),
        "evaluate_cpu_s": round(cpu, 1),
        "evaluate_workers_cpu_s": round(workers_cpu, 1),
        "goal_wall_s_on_2_cores": 60,
        "completeness_view_wise": m["completeness"]["view_wise_mean"],
        "recall_native_miou": (rec.get("native") or {}).get("miou"),
        "built": built,
    }
    if args.reference:
        ref = _reference_candidates(out, gt, cfg)
        result["reference"] = ref
        result["reference_evaluate_cpu_s_estimate"] = round(
            cpu - ref["fast_candidates_cpu_s"] + ref["reference_candidates_cpu_s"], 1
        )
    result["load_average"] = [round(load0[0], 2), round(os.getloadavg()[0], 2)]
    return result


def garfield_markdown(r: dict, argv: list[str]) -> str:
    from tools.benchmarks_md import machine_line

    lines = [
        "## Evaluation: six GARField-layout query sets of three 320x240 views",
        "",
        f"`python -m tools.benchmark_eval {' '.join(argv)}` on {machine_line()}, "
        f"{time.strftime('%Y-%m-%d %H:%M')}; 1-minute load average {r['load_average'][0]} before, "
        f"{r['load_average'][1]} after.",
        "",
        f"`{r['command']}`: {r['query_sets']} query sets, group recall on {r['recall_views']} views "
        f"({r['candidates_per_view']:.0f} candidates per view), num_threads {r['num_threads']}.",
        "",
        "| | wall s | CPU s (main process + worker processes) |",
        "|---|---|---|",
        f"| evaluate | {r['evaluate_wall_s']} | {r['evaluate_cpu_s']} + {r['evaluate_workers_cpu_s']} |",
    ]
    if "reference" in r:
        ref = r["reference"]
        lines += [
            f"| group-recall candidates, first implementation (1 thread) | | {ref['reference_candidates_cpu_s']} |",
            f"| group-recall candidates, now (1 thread) | | {ref['fast_candidates_cpu_s']} |",
            f"| evaluate, first implementation (estimate) | | {r['reference_evaluate_cpu_s_estimate']} |",
            "",
            f"Candidates identical on every view: {ref['identical']}.",
        ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# the planted case


def run_planted(args) -> dict:
    from h2g_points.config import Config
    from h2g_points.eval.completeness import affinity_map, completeness, threshold_grid
    from h2g_points.eval.recall import group_recall, view_candidates
    from tools.benchmarks_md import machine_line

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
    workers = args.threads or 1
    load_start = os.getloadavg()[0]
    comp_times, cand_times, cand_cpu, budget_times = [], [], [], []
    comp = cands = rec = None
    for r in range(args.repeats):
        t0 = time.perf_counter()
        maps = [affinity_map(v, click) for v in views]
        comp = completeness(maps, gt, t)
        comp_times.append(time.perf_counter() - t0)
        c0, t0 = _cpu(), time.perf_counter()
        cands = view_candidates(
            feat,
            ec.eps_schedule,
            min_size=ec.min_size,
            max_nodes=ec.max_candidates,
            max_points=ec.max_cluster_points,
            seed=r,
            workers=workers,
        )
        cand_times.append(time.perf_counter() - t0)
        cand_cpu.append(_cpu() - c0)
        t0 = time.perf_counter()
        rec = group_recall(cands, groups, ec.budgets, ec.budget_seeds, n_pixels=h * w).summary(ec.auc_budgets)
        budget_times.append(time.perf_counter() - t0)
    return {
        "case": "planted",
        "size": f"{w}x{h}",
        "dim": args.dim,
        "repeats": args.repeats,
        "workers": workers,
        "completeness_s": statistics.median(comp_times),
        "candidates_s": statistics.median(cand_times),
        "candidates_cpu_s": statistics.median(cand_cpu),
        "recall_budgets_s": statistics.median(budget_times),
        "candidates": len(cands),
        "planted_groups": len(groups),
        "native_miou": rec["native"]["miou"],
        "native_r75": rec["native"]["r@0.75"],
        "completeness_view_wise": comp.view_wise_mean,
        "load_average": [round(load_start, 1), round(os.getloadavg()[0], 1)],
        "machine": machine_line(),
    }


def planted_markdown(r: dict, argv: list[str]) -> str:
    from h2g_points.config import Config

    ec = Config().eval
    return (
        "## Evaluation protocols (planted view)\n\n"
        f"`python -m tools.benchmark_eval {' '.join(argv)}` - {r['machine']}\n\n"
        f"Median of {r['repeats']} runs on a shared 2-core machine (1-minute load average "
        f"{r['load_average'][0]} at the start, {r['load_average'][1]} at the end).\n\n"
        "| step | seconds |\n|---|---|\n"
        f"| 3D Completeness: 3 views x 2 levels x {ec.thresholds} thresholds (with affinity maps) "
        f"| {r['completeness_s']:.2f} |\n"
        f"| group-recall candidates: recursive HDBSCAN, {len(ec.eps_schedule)} epsilons, "
        f"subsample {ec.max_cluster_points} px per leaf, {r['workers']} thread(s) | {r['candidates_s']:.1f} |\n"
        f"| budgeted recall: {len(ec.budgets)} budgets x {ec.budget_seeds} seeds | {r['recall_budgets_s']:.2f} |\n\n"
        f"{r['size']} view, D = {r['dim']}: {r['candidates']} candidates for {r['planted_groups']} planted groups, "
        f"native mIoU {r['native_miou']:.3f}, R@0.75 {r['native_r75']:.3f}; "
        f"completeness (view-wise) {r['completeness_view_wise']:.3f}.\n"
    )


def main() -> int:
    from tools.benchmarks_md import update_section

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", choices=["garfield", "planted"], default="garfield")
    ap.add_argument(
        "--threads", type=int, default=None, help="num_threads (default: the preset's, 0 = all cores)"
    )
    ap.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md alone")
    g = ap.add_argument_group("garfield case")
    g.add_argument("--root", type=Path, default=Path("/tmp/h2g_bench_eval"), help="cache folder")
    g.add_argument(
        "--out", type=Path, default=None, help="an output folder with OUT/scene (default: train one)"
    )
    g.add_argument("--preset", default="quick", help="config preset of the training and of evaluate")
    g.add_argument("--queries", type=int, default=6)
    g.add_argument("--query-views", type=int, default=3)
    g.add_argument("--reference", action="store_true", help="also time the first implementation per view")
    p = ap.add_argument_group("planted case")
    p.add_argument("--size", default="800x600")
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    argv = [a for a in sys.argv[1:] if a != "--no-write"]
    if args.threads:  # BLAS too (torch and the eval threads follow num_threads)
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.threads)
    if args.case == "garfield":
        result = run_garfield(args)
        md, section = garfield_markdown(result, argv), "eval_garfield"
    else:
        result = run_planted(args)
        md, section = planted_markdown(result, argv), "eval"
    print(json.dumps(result, indent=2))
    if not args.no_write:
        update_section(section, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
