"""The whole pipeline, the top floor of the package: it drives every stage, in the data's order.

- :func:`run_all` (``h2g-points run SCENE --out OUT``): the colour stage, the supervision (which
  sees the fitted splats' geometry), the grouping stage, export and the per-view label renders into
  ``OUT`` (the work folder is ``OUT/work``).
- :func:`run_demo` (``h2g-points demo [--out DIR] [--quick]``), the project's main job on an embedded
  default: a synthetic tabletop scene with a ground-truth hierarchy is generated (no weights, no
  network), then :func:`run_all` runs on it with the ``builtin`` proposals and descriptors, and the
  evaluation protocols after it. ``DIR/report.md`` collects the metrics, the timings and pictures
  (level renders of a few views and a viewer screenshot). Every stage is resumable: rerunning the
  command reuses what is finished. Presets ``demo`` (under 10 minutes on 2 cores) and ``quick``
  (about two minutes; what CI runs); the scene's size is part of the table below, not of the config.

The verbs are registered in :mod:`h2g_points.commands`.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from h2g_points.config import apply_num_threads, load_config
from h2g_points.layout import OutDir, WorkDir


def run_all(scene_dir, out_dir, cfg, resume: bool | str = "auto") -> dict:
    """Colour stage, supervision, grouping stage, export and per-view renders into ``OUT`` (work:
    OUT/work). The colour stage comes first so that the supervision can use the fitted splats'
    depth, normals and 3D segments (``supervision.geometry``).

    ``resume`` as in :func:`h2g_points.train.pipeline.train` (``"auto"``, ``"resume"``, ``"fresh"``;
    ``True`` is ``"resume"``). Except with ``"fresh"``, an export whose settings and inputs are
    unchanged is reused, and so are the renders made from it.
    """
    from h2g_points.export.manifest import export_fingerprint, export_is_current
    from h2g_points.export.pipeline import export_work
    from h2g_points.export.renders import render_levels
    from h2g_points.supervision.pipeline import supervise_scene
    from h2g_points.train.pipeline import train
    from h2g_points.train.resume import check_mode
    from h2g_points.utils.io import check_writable
    from h2g_points.utils.log import note

    mode = check_mode({True: "resume", False: "auto"}.get(resume, resume))
    scene_dir = Path(scene_dir)
    out = OutDir(out_dir)
    work = WorkDir(out.root / "work")
    check_writable(out.root)
    timings = {}
    t0 = time.perf_counter()
    reports = train(scene_dir, work.root, cfg, stage="colour", resume=mode)
    timings["colour_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    supervise_scene(scene_dir, work.root, cfg)
    timings["supervise_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # the grouping fingerprint holds the supervision files' settings hashes (their cues included):
    # a supervision that changed since the features were written retrains the grouping stage
    reports.update(train(scene_dir, work.root, cfg, stage="grouping", resume=mode))
    timings["grouping_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if mode != "fresh" and export_is_current(out, export_fingerprint(work, cfg)):
        note(f"export: {out.export_dir} was made with the same settings and inputs, reused")
    else:
        export_work(work.root, out.root, cfg)
    timings["export_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if mode == "fresh" and out.renders_dir.exists():
        shutil.rmtree(out.renders_dir)
    render_levels(out.root, cfg, views="all")
    timings["render_levels_s"] = time.perf_counter() - t0
    work.update_meta(timings=timings)
    reports["timings"] = timings
    return reports


# scene generator settings of each demo variant (views, width, height)
DEMO_SCENES = {
    "demo": {"preset": "tabletop", "views": 32, "size": (320, 240)},
    "quick": {"preset": "tabletop", "views": 16, "size": (224, 168)},
}


def run_demo(out_dir="h2g_demo", quick: bool = False, cfg=None) -> Path:
    """Run the demo into ``out_dir``; returns the path of ``report.md``."""
    from h2g_points.eval.pipeline import evaluate
    from h2g_points.scene.synth import make_synthetic_scene

    variant = "quick" if quick else "demo"
    if cfg is None:
        cfg = load_config(variant)
    apply_num_threads(cfg)
    spec = DEMO_SCENES[variant]
    out = OutDir(out_dir)
    from h2g_points.utils.io import check_writable, make_dirs

    check_writable(out.root)
    make_dirs(out.root)
    scene_dir = out.root / "scene"
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    if not (scene_dir / "gt" / "synth.json").exists():
        if scene_dir.exists():  # a half-made scene of an interrupted run
            shutil.rmtree(scene_dir)
        make_synthetic_scene(
            scene_dir,
            preset=spec["preset"],
            seed=cfg.seed,
            views=spec["views"],
            size=spec["size"],
            oracle=True,
        )
    timings["synth_s"] = time.perf_counter() - t0

    reports = run_all(scene_dir, out.root, cfg, resume="auto")
    timings.update(reports.get("timings", {}))

    t0 = time.perf_counter()
    metrics = evaluate(out.root, scene_dir / "gt", cfg)
    timings["eval_s"] = time.perf_counter() - t0

    pictures = _pictures(out, cfg)
    report = _report(out, variant, spec, cfg, reports, metrics, timings, pictures)
    return report


def _pictures(out: OutDir, cfg) -> dict:
    """A few level renders (overlays) and a viewer screenshot, copied under OUT/report/."""
    pics: dict = {"renders": [], "screenshot": None, "screenshot_error": None}
    folder = out.root / "report"
    folder.mkdir(exist_ok=True)
    stems = (
        sorted(p.name for p in out.renders_dir.iterdir() if p.is_dir()) if out.renders_dir.exists() else []
    )
    pick = stems[:: max(1, len(stems) // 3)][:3]
    for stem in pick:
        row = []
        for k in range(cfg.export.levels):
            src = out.render_overlay(stem, k)
            if src.exists():
                dst = folder / f"{stem}_level_{k}.png"
                shutil.copyfile(src, dst)
                row.append(dst.relative_to(out.root).as_posix())
        pics["renders"].append((stem, row))
    try:
        from h2g_points.export.viewer import take_screenshots

        shots = {k: folder / f"viewer_level_{k}.png" for k in range(cfg.export.levels)}
        # open3d offscreen where it can render, else the CPU splat rasteriser (it says which)
        pics["renderer"] = take_screenshots(out.root, shots, size=(800, 600))
        pics["screenshots"] = [p.relative_to(out.root).as_posix() for p in shots.values()]
        pics["screenshot"] = pics["screenshots"][0]
    except Exception as exc:  # a broken export or an unwritable folder: the report says so
        pics["screenshot_error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
    return pics


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _report(out: OutDir, variant, spec, cfg, reports, metrics, timings, pictures) -> Path:
    from h2g_points.utils.io import atomic_write_text

    lines = [
        f"# h2g_points demo ({variant})",
        "",
        f"Synthetic `{spec['preset']}` scene, {spec['views']} views at {spec['size'][0]}x{spec['size'][1]}, "
        f"seed {cfg.seed}; proposals `{cfg.supervision.proposals}`, descriptors `{cfg.supervision.descriptors}`, "
        f"variant `{cfg.grouping.variant}`, {cfg.grouping.iterations} grouping iterations.",
        "",
        "## Timings",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k.removesuffix('_s')} | {v:.1f} |" for k, v in timings.items()]
    lines += [f"| **total** | {sum(timings.values()):.1f} |", ""]
    colour = reports.get("colour", {})
    if "test_psnr" in colour:
        lines += [
            f"Colour stage: {colour.get('splats')} splats, held-out PSNR {_fmt(colour.get('test_psnr'), 2)} dB.",
            "",
        ]
    lines += ["## Metrics", ""]
    if out.metrics_md.exists():
        lines += [out.metrics_md.read_text().strip(), ""]
    else:
        lines += ["```json", json.dumps(metrics, indent=1)[:4000], "```", ""]
    lines += ["## Level renders", ""]
    for stem, row in pictures["renders"]:
        lines += [f"**{stem}** (levels coarse to fine)", ""]
        lines += [" ".join(f"![{stem} level {k}]({p})" for k, p in enumerate(row)), ""]
    lines += ["## Viewer", ""]
    if pictures.get("screenshots"):
        lines += [" ".join(f"![viewer level {k}]({p})" for k, p in enumerate(pictures["screenshots"])), ""]
        spin = f"h2g-points view {out.root} --turntable {out.root / 'turntable'}"
        lines += [f"Drawn by the {pictures['renderer']}; `{spin}` draws 24 pictures on an orbit.", ""]
    else:
        lines += [f"(no screenshot: {pictures['screenshot_error']})", ""]
    lines += [
        "## Files",
        "",
        "- `export/points_levels.ply`: every splat with `level_0` (coarsest) .. `level_{L-1}` labels",
        "- `export/level_<k>.ply`, `export/hierarchy.json`, `export/features.npz`",
        "- `renders/<view>/level_<k>.png` (uint16 label maps) and `overlay_level_<k>.png`",
        "- `metrics.json`, `metrics.md`; `work/` holds supervision, checkpoints and `meta.json`",
        "",
        "Open the cloud: `h2g-points view " + str(out.root) + "`.",
    ]
    return atomic_write_text(out.report, "\n".join(lines) + "\n")
