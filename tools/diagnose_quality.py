"""Where the hierarchy is lost: the ceiling at every step from the 2D trees to the named levels.

    python -m tools.diagnose_quality --scene SCENE --work WORK --out OUT        # one finished run
    python -m tools.diagnose_quality --presets tabletop cluttered --seeds 0 1 2 \
        --proposals builtin oracle --root /tmp/h2g_diagnose --eval --write      # make and measure runs

The steps (2D tree, ray ball, splat ball, tree node, named levels) and the splat coverage are
:mod:`h2g_points.eval.chain`'s; this tool makes the runs (synthetic scene, colour stage shared by the
proposal sources, supervision, grouping, export; with ``--eval`` also ``h2g-points eval``), prints
one JSON document and the tables, and with ``--write`` puts the tables (means over the seeds, with
the group counts of the named levels and the 3D Completeness) into the "diagnose" section of
BENCHMARKS.md. Runs under ``--root`` are reused.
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
from h2g_points.layout import WorkDir
from tools.benchmark_quality import root_consistency

diagnose = quality_chain
table = chain_table


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# making runs


def make_run(
    root: Path,
    preset: str,
    seed: int,
    proposals: str,
    config: str,
    sets: list[str],
    views: int,
    size,
    completeness: bool = False,
):
    """Synthetic scene, colour stage (shared by the proposal sources), supervision, grouping, export;
    with ``completeness`` also the evaluation (``h2g-points eval``: 3D Completeness, group recall)."""
    from h2g_points.config import load_config
    from h2g_points.export.pipeline import export_work
    from h2g_points.layout import OutDir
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
    if completeness and not out.metrics_json.exists():
        from h2g_points.eval.pipeline import evaluate

        log(f"[{preset} s{seed} {proposals}] evaluate")
        evaluate(out.root, scene / "gt", cfg)
    return scene, work.root, out.root, cfg


EXPORT_VARIANTS = {
    "table features": ["export.features=table"],
    "HDBSCAN tree": ["export.tree=hdbscan"],
    "levels by eps": ["export.level_rule=eps"],
    "no propagation": ["export.min_weight=0"],
    "together 0.3": ["export.level_together=0.3"],
    "together 0.7": ["export.level_together=0.7"],
    "levels by children": ["export.level_scope=children"],
    "levels by subtree": ["export.level_scope=subtree"],
    "levels by both": ["export.level_scope=both"],
    "before (table, HDBSCAN, eps)": [
        "export.features=table",
        "export.tree=hdbscan",
        "export.level_rule=eps",
        "export.min_weight=0",
    ],
}


def export_variant(scene: Path, work: Path, out: Path, cfg, name: str, sets: list[str]) -> dict:
    """Re-export a finished run with other export settings into a sibling folder; its chain."""
    import dataclasses

    from h2g_points.config import load_config
    from h2g_points.export.pipeline import export_work

    slug = "".join(ch if ch.isalnum() else "_" for ch in name)
    vout = out.parent / f"out_{slug}"
    vcfg = dataclasses.replace(cfg, export=load_config(None, sets).export)
    if not (vout / "export" / "hierarchy.json").exists():
        export_work(work, vout, vcfg)
    return quality_chain(scene, work, vout, vcfg)


def completeness_of(out_dir: Path) -> dict | None:
    """The paper's 3D Completeness (view-wise) of an evaluated output, per level and mean."""
    path = Path(out_dir) / "metrics.json"
    if not path.exists():
        return None
    comp = (json.loads(path.read_text()).get("completeness")) or {}
    if "view_wise_mean" not in comp:
        return None
    out = {k: v["view_wise"] for k, v in comp.get("levels", {}).items()}
    out["mean"] = comp["view_wise_mean"]
    return out


def variants_table(default: list[dict], variants: dict[str, list[dict]]) -> str:
    """Markdown: the export's alternatives on the same trained runs (means over levels and seeds)."""

    def m(rs, step):
        return np.mean([np.mean([v for v in r["means"][step].values() if v is not None]) for r in rs])

    lines = [
        "| export | tree_node | level_any | level_same | groups per level |",
        "|---|---|---|---|---|",
    ]
    for name, rs in [("this export (default)", default), *variants.items()]:
        counts = np.mean([r["exported_groups"] for r in rs], axis=0)
        lines.append(
            f"| {name} | {m(rs, 'tree_node'):.3f} | {m(rs, 'level_any'):.3f} | {m(rs, 'level_same'):.3f} | "
            + " / ".join(f"{c:.1f}" for c in counts)
            + " |"
        )
    return "\n".join(lines)


def _quality_cells(rs: list[dict], comps: list[float]) -> str:
    """'Completeness | same level per GT level | any level' cells of a table row (means over runs)."""
    levels = list(rs[0]["means"]["level_same"])
    same = [np.mean([r["means"]["level_same"][lv] for r in rs]) for lv in levels]
    anyl = np.mean([np.mean(list(r["means"]["level_any"].values())) for r in rs])
    comp = f"{np.mean(comps):.3f}" if comps else "-"
    return f"{comp} | " + " / ".join(f"{v:.3f}" for v in same) + f" | {anyl:.3f}"


def proposals_table(results: dict) -> str:
    """Markdown: every preset's proposal sources side by side (means over seeds): the supervision's
    root precision (docs of tools.benchmark_quality.root_consistency), 3D Completeness (view-wise
    mean), and the best exported group of the same named level per GT level, and of any level."""
    lines = [
        "| scene | proposals | root precision group / object | Completeness | same level group / object / part "
        "| any level (mean) |",
        "|---|---|---|---|---|---|",
    ]
    for (preset, prop), rs in results.items():
        comps = [c["mean"] for c in (completeness_of(r["out"]) for r in rs) if c]
        roots = [r.get("roots") or {} for r in rs]
        rp = [
            np.nanmean([x.get(f"root_precision_{lv}", np.nan) for x in roots]) for lv in ("group", "object")
        ]
        lines.append(f"| {preset} | {prop} | {rp[0]:.2f} / {rp[1]:.2f} | {_quality_cells(rs, comps)} |")
    return "\n".join(lines)


def compare_table(named: list[tuple[str, dict]]) -> str:
    """Markdown: runs of the same presets and seeds with other settings side by side, ``named`` a list
    of (name, results) as :func:`proposals_table` takes them; groups per named level against the
    ground truth's (means over seeds)."""
    lines = [
        "| scene | settings | root precision group | Completeness | same level group / object / part "
        "| any level (mean) | groups per level (truth) |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = sorted({k for _, res in named for k in res}, key=lambda k: (k[0], k[1]))
    for key in keys:
        for name, res in named:
            rs = res.get(key)
            if not rs:
                continue
            comps = [c["mean"] for c in (completeness_of(r["out"]) for r in rs) if c]
            rp = np.nanmean([(r.get("roots") or {}).get("root_precision_group", np.nan) for r in rs])
            counts = np.mean([r["exported_groups"] for r in rs], axis=0)
            gt = np.mean([list(r["gt_groups"].values()) for r in rs], axis=0)
            lines.append(
                f"| {key[0]} ({key[1]}, {len(rs)} seeds) | {name} | {rp:.2f} | {_quality_cells(rs, comps)} | "
                + " / ".join(f"{c:.1f}" for c in counts)
                + " ("
                + " / ".join(f"{g:.1f}" for g in gt)
                + ") |"
            )
    return "\n".join(lines)


def _with_roots(results: dict) -> dict:
    """``results`` with root precision computed for the runs of older JSONs that lack it."""
    for rs in results.values():
        for r in rs:
            if "roots" not in r:
                r["roots"] = root_consistency(Path(r["scene"]), WorkDir(r["work"]).supervision_dir)
    return results


def compare(args) -> int:
    """``--compare NAME=JSON ...``: the runs of several invocations (other settings) side by side;
    with --write, into BENCHMARKS.md's section ``--section``."""
    from tools.benchmarks_md import machine_line

    named, commands = [], []
    for item in args.compare:
        name, _, path = item.partition("=")
        doc = json.loads(Path(path).read_text())
        commands.append(f"`{doc.get('command') or path}` ({name}, {doc.get('date', '?')})")
        res = {tuple(k.split("|")): v for k, v in doc.items() if "|" in k and isinstance(v, list)}
        named.append((name, _with_roots(res)))
    md = "\n".join(
        [
            "## Quality chain: supervision settings side by side",
            "",
            f"On {machine_line()}; the runs of " + "; ".join(commands) + ".",
            "",
            compare_table(named),
            "",
        ]
    )
    print(md)
    if args.write:
        from tools.benchmarks_md import update_section

        update_section(args.section, md)
    return 0


def markdown(results: dict, args, seconds: float, variants: dict | None = None) -> str:
    from tools.benchmarks_md import machine_line

    cmd = getattr(args, "command", None) or "python -m tools.diagnose_quality " + shlex.join(sys.argv[1:])
    lines = [
        "## Quality chain: what each step keeps of the 2D supervision",
        "",
        f"`{cmd}` on {machine_line()}, {time.strftime('%Y-%m-%d')} ({seconds / 60:.0f} min, cached runs reused).",
        "",
        "Per ground-truth level, the best IoU each step still allows (h2g_points.eval.chain): `2d_tree` the "
        "best node of each training view's supervision forest; `ray_ball` a ball around a region's mean "
        "rendered feature in the held-out views; `splat_ball` the same over the splats matched to GT "
        "points with the features the export clusters; `tree_node` the best node of hierarchy.json; "
        "`level_any` / `level_same` the best group of any named level / of the same level; "
        "`table_ball` (not a step) the trained per-splat vectors themselves. `keep`: the ratio of a step's "
        "mean to the step before. Means over the seeds.",
        "",
        "The proposal sources side by side (root precision: the fraction of leaf pairs under one root "
        "of a view's supervision that lie in one GT node; Completeness: view-wise mean over the levels):",
        "",
        proposals_table(results),
        "",
    ]
    for (preset, prop), rs in results.items():
        seeds = [int(Path(r["scene"]).parent.name.split("_s")[-1]) for r in rs]
        counts = np.mean([r["exported_groups"] for r in rs], axis=0)
        gt = np.mean([list(r["gt_groups"].values()) for r in rs], axis=0)
        comps = [c for c in (completeness_of(r["out"]) for r in rs) if c]
        lines += [f"### {preset}, {prop} proposals (seeds {seeds})", "", chain_table(rs), ""]
        lines.append(
            "Groups per named level (mean over seeds): "
            + ", ".join(f"{e:.1f}" for e in counts)
            + " against the ground truth's "
            + ", ".join(f"{g:.1f}" for g in gt)
            + ". Splats that no supervised ray saw (propagated labels): "
            + f"{np.mean([r['coverage']['no_weight'] / r['coverage']['splats'] for r in rs]):.0%}."
        )
        if comps:
            keys = [k for k in comps[0] if k != "mean"]
            lines.append(
                "3D Completeness, view-wise: "
                + ", ".join(f"{k} {np.mean([c[k] for c in comps]):.3f}" for k in keys)
                + f", mean {np.mean([c['mean'] for c in comps]):.3f}."
            )
        lines.append("")
        if variants and (preset, prop) in variants:
            lines += [
                "The export's alternatives on the same trained features (docs/METHOD.md):",
                "",
                variants_table(rs, variants[(preset, prop)]),
                "",
            ]
    return "\n".join(lines)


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
    ap.add_argument(
        "--from-json",
        nargs="+",
        default=None,
        metavar="JSON[@PROPOSALS]",
        help="tables from the JSON earlier invocations printed (no runs; FILE@oracle keeps that file's oracle "
        "runs only); with --write, into BENCHMARKS.md",
    )
    ap.add_argument(
        "--command", default=None, help="with --from-json: the command that made it (older JSONs lack it)"
    )
    ap.add_argument(
        "--compare",
        nargs="+",
        default=None,
        metavar="NAME=JSON",
        help="the runs of earlier invocations (other settings, same presets) side by side; with --write, "
        "into BENCHMARKS.md's section --section",
    )
    ap.add_argument("--section", default="diagnose_compare", help="with --compare --write: the section")
    ap.add_argument("--eval", action="store_true", help="also evaluate every run (3D Completeness)")
    ap.add_argument(
        "--export-variants",
        nargs="*",
        default=None,
        metavar="NAME",
        help="also re-export every run with the export's alternatives (features, tree, level rule, propagation); "
        f"names pick some of them (default all: {', '.join(EXPORT_VARIANTS)})",
    )
    args = ap.parse_args()
    unknown = sorted(set(args.export_variants or ()) - set(EXPORT_VARIANTS))
    if unknown:
        ap.error(f"--export-variants: unknown {unknown}; expected some of {list(EXPORT_VARIANTS)}")
    os.environ.setdefault("H2G_PROGRESS", "0")
    if args.compare:
        return compare(args)
    if args.from_json:
        return from_json(args)
    t0 = time.perf_counter()
    results: dict[tuple[str, str], list[dict]] = {}
    variants: dict[tuple[str, str], dict[str, list[dict]]] = {}
    if args.scene:
        if not (args.work and args.out):
            ap.error("--scene needs --work and --out")
        r = diagnose(args.scene, args.work, args.out)
        results[("run", "given")] = [r]
    for preset in args.presets:
        for prop in args.proposals:
            for seed in args.seeds:
                scene, work, out, cfg = make_run(
                    args.root, preset, seed, prop, args.config, args.set, args.views, args.size, args.eval
                )
                log(f"[{preset} s{seed} {prop}] diagnose")
                r = diagnose(scene, work, out, cfg)
                r["roots"] = root_consistency(Path(scene), WorkDir(work).supervision_dir)
                results.setdefault((preset, prop), []).append(r)
                if args.export_variants is not None:
                    for name in args.export_variants or EXPORT_VARIANTS:
                        sets = EXPORT_VARIANTS[name]
                        log(f"[{preset} s{seed} {prop}] export variant: {name}")
                        chain = export_variant(Path(scene), Path(work), Path(out), cfg, name, sets)
                        variants.setdefault((preset, prop), {}).setdefault(name, []).append(chain)
    doc = {"|".join(k): v for k, v in results.items()}
    doc["export_variants"] = {"|".join(k): v for k, v in variants.items()}
    doc["seconds"] = time.perf_counter() - t0
    doc["command"] = "python -m tools.diagnose_quality " + shlex.join(sys.argv[1:])
    doc["date"] = time.strftime("%Y-%m-%d")
    print(json.dumps(doc, indent=1))
    for (preset, prop), rs in results.items():
        log(f"\n{preset}, {prop} ({len(rs)} runs)\n" + table(rs))
    if args.write and args.presets:
        from tools.benchmarks_md import update_section

        update_section(
            "diagnose",
            markdown({k: v for k, v in results.items() if k[0] != "run"}, args, doc["seconds"], variants),
        )
    return 0


def from_json(args) -> int:
    """The tables of an earlier invocation's JSON (root precision computed where it lacks it)."""
    results, variants, seconds, commands = {}, {}, 0.0, []
    for item in args.from_json:  # several: their tables side by side (a later file's runs win)
        path, _, only = item.partition("@")
        doc = json.loads(Path(path).read_text())
        commands.append(doc.get("command") or path)
        seconds += doc.get("seconds", 0.0)

        def kept(key: str, only: str = only) -> bool:
            return "|" in key and (not only or key.split("|")[1] == only)

        results.update({tuple(k.split("|")): v for k, v in doc.items() if kept(k)})
        variants.update(
            {tuple(k.split("|")): v for k, v in (doc.get("export_variants") or {}).items() if kept(k)}
        )
    args.command = args.command or " ; ".join(commands)
    _with_roots(results)
    md = markdown(
        {k: v for k, v in results.items() if k[0] != "run"}, args, doc.get("seconds", 0.0), variants
    )
    print(md)
    if args.write:
        from tools.benchmarks_md import update_section

        update_section("diagnose", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
