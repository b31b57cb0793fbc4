"""``h2g-points train``: both training stages in order, with the resolved config, versions and
timings written into the work folder (``h2g-points run``, the whole pipeline, is
:func:`h2g_points.pipeline.run_all`)."""

from __future__ import annotations

import platform
import time

from h2g_points.errors import InputError
from h2g_points.layout import WorkDir


def versions() -> dict:
    import numpy
    import pycolmap
    import torch

    from h2g_points import __version__

    return {
        "h2g_points": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "pycolmap": pycolmap.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def _mark_done(work: WorkDir, stage: str, fp) -> None:
    work.update_meta(done={stage: fp.hash}, fingerprints={stage: fp.to_dict()})


def train(scene_dir, work_dir, cfg, stage: str = "all", resume: bool | str = "auto") -> dict:
    """Run the colour stage, the grouping stage, or both; returns the stage reports.

    ``resume``: ``"auto"`` (reuse a finished stage, continue a checkpoint made with the same settings
    and inputs, restart what changed: :mod:`h2g_points.train.resume`), ``"resume"`` (the same, but a
    change is an error) or ``"fresh"`` (start over); ``True`` means ``"resume"``, ``False`` ``"auto"``.
    """
    import torch

    from h2g_points.config import apply_num_threads, save_config
    from h2g_points.scene import init_splats
    from h2g_points.scene.resolution import load_working_scene
    from h2g_points.splats import Splats
    from h2g_points.train.colour import train_colour
    from h2g_points.train.grouping import train_grouping
    from h2g_points.train.resume import (
        check_mode,
        colour_fingerprint,
        grouping_fingerprint,
        grouping_settings,
        plan_stage,
        precheck_settings,
    )
    from h2g_points.utils.io import check_writable, remove_stale_tmp

    if stage not in ("all", "colour", "grouping"):
        raise InputError(f"--stage: expected all, colour or grouping, got {stage!r}")
    mode = check_mode({True: "resume", False: "auto"}.get(resume, resume))
    apply_num_threads(cfg)
    torch.manual_seed(cfg.seed)
    scene = load_working_scene(scene_dir, cfg.scene, cfg.colour.image_scale)
    check_train_views(scene, cfg)
    work = WorkDir(work_dir)
    check_writable(work.root, "work folder")
    work.check_scene(scene_dir)
    work.read_meta()  # a damaged meta.json is named before anything is written
    colour_fp = colour_fingerprint(cfg, scene)
    if mode == "resume":  # refuse changed settings before any work
        if stage in ("all", "colour"):
            precheck_settings("colour", colour_fp.settings, work.colour_checkpoint, work.splats_file)
        if stage in ("all", "grouping"):
            precheck_settings(
                "grouping", grouping_settings(cfg), work.grouping_checkpoint, work.features_file
            )
    work.bind_scene(scene_dir)
    for folder in (work.root, work.colour_dir, work.grouping_dir):
        remove_stale_tmp(folder)
    save_config(cfg, work.config_file)
    work.update_meta(versions=versions())
    reports: dict = {}

    if stage in ("all", "colour"):
        plan = plan_stage(
            "colour", colour_fp, work.splats_file, work.colour_checkpoint, mode, cfg.colour.iterations
        )
        if plan.action == "reuse":
            reports["colour"] = {"skipped": "finished earlier with the same settings"}
        else:
            t0 = time.perf_counter()
            init = init_splats(scene, cfg.scene, seed=cfg.seed)
            trainer = train_colour(scene, work, init, cfg, state=plan.state, fingerprint=colour_fp)
            metrics = getattr(trainer, "metrics", {})
            reports["colour"] = {
                "seconds": time.perf_counter() - t0,
                "loop_seconds": getattr(trainer, "elapsed", None),
                "iterations": trainer.iteration,
                "initial_splats": len(init),
                "splats": int(trainer.params["means"].shape[0]),
                "test_psnr": metrics.get("psnr"),
                "initial_test_psnr": getattr(trainer, "initial_metrics", {}).get("psnr"),
                "test_views": metrics.get("views"),
            }
            work.update_meta(timings={"colour_s": reports["colour"]["seconds"]}, colour=reports["colour"])
            _mark_done(work, "colour", colour_fp)

    if stage in ("all", "grouping"):
        if not work.splats_file.exists():
            raise InputError(
                f"{work.splats_file}: no fitted splats; run 'h2g-points train --stage colour' first"
            )
        splats = Splats.load(work.splats_file)
        grouping_fp = grouping_fingerprint(cfg, scene, work, splats)
        plan = plan_stage(
            "grouping",
            grouping_fp,
            work.features_file,
            work.grouping_checkpoint,
            mode,
            cfg.grouping.iterations,
        )
        if plan.action == "reuse":
            reports["grouping"] = {"skipped": "finished earlier with the same settings"}
        else:
            t0 = time.perf_counter()
            trainer = train_grouping(scene, work, splats, cfg, state=plan.state, fingerprint=grouping_fp)
            seconds = time.perf_counter() - t0
            last = trainer.history[-1] if trainer.history else {}
            reports["grouping"] = {
                "seconds": seconds,
                "loop_seconds": trainer.elapsed,
                "iterations": trainer.iteration,
                "iterations_per_s": trainer.iterations_run / max(trainer.elapsed, 1e-9),
                "views": len(trainer.pools or []),
                "final": last,
            }
            work.update_meta(timings={"grouping_s": seconds}, grouping=reports["grouping"])
            _mark_done(work, "grouping", grouping_fp)
    return reports


def check_train_views(scene, cfg) -> None:
    """Training needs at least one training view: a scene whose every view is held out is an error."""
    if not scene.train_views:
        raise InputError(
            f"scene {scene.root}: no training view: {len(scene.views)} view(s), and scene.holdout_every="
            f"{cfg.scene.holdout_every} holds out view 0; set scene.holdout_every=0 to train on every view"
        )
