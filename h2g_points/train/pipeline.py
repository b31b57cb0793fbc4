"""``h2g-points train``: both training stages in order, with the resolved config, versions and
timings written into the work folder (``h2g-points run``, the whole pipeline, is
:func:`h2g_points.pipeline.run_all`)."""

from __future__ import annotations

import json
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


def _stage_done(work: WorkDir, stage: str, cfg) -> bool:
    if not work.meta_file.exists():
        return False
    meta = json.loads(work.meta_file.read_text())
    done = meta.get("done", {}).get(stage)
    from h2g_points.utils.io import settings_hash

    return bool(done) and done == settings_hash(_stage_settings(cfg, stage))


def _stage_settings(cfg, stage: str) -> dict:
    from h2g_points.config import to_dict

    d = to_dict(cfg)
    keys = {
        "colour": ("seed", "scene", "colour"),
        "grouping": ("seed", "scene", "colour", "supervision", "grouping", "loss"),
    }
    return {k: d[k] for k in keys[stage]}


def _mark_done(work: WorkDir, stage: str, cfg) -> None:
    from h2g_points.utils.io import settings_hash

    work.update_meta(done={stage: settings_hash(_stage_settings(cfg, stage))})


def train(scene_dir, work_dir, cfg, stage: str = "all", resume: bool = False) -> dict:
    """Run the colour stage, the grouping stage, or both; returns the stage reports."""
    import torch

    from h2g_points.config import apply_num_threads, save_config
    from h2g_points.scene import init_splats
    from h2g_points.scene.resolution import load_working_scene
    from h2g_points.splats import Splats
    from h2g_points.train.colour import train_colour
    from h2g_points.train.grouping import train_grouping

    if stage not in ("all", "colour", "grouping"):
        raise InputError(f"--stage: expected all, colour or grouping, got {stage!r}")
    apply_num_threads(cfg)
    torch.manual_seed(cfg.seed)
    scene = load_working_scene(scene_dir, cfg.scene, cfg.colour.image_scale)
    work = WorkDir(work_dir)
    work.bind_scene(scene_dir)
    save_config(cfg, work.config_file)
    work.update_meta(versions=versions())
    reports: dict = {}

    if stage in ("all", "colour"):
        if resume and work.splats_file.exists() and _stage_done(work, "colour", cfg):
            reports["colour"] = {"skipped": "finished earlier with the same settings"}
        else:
            t0 = time.perf_counter()
            init = init_splats(scene, cfg.scene, seed=cfg.seed)
            trainer = train_colour(scene, work, init, cfg, resume=resume)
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
            _mark_done(work, "colour", cfg)

    if stage in ("all", "grouping"):
        if not work.splats_file.exists():
            raise InputError(
                f"{work.splats_file}: no fitted splats; run 'h2g-points train --stage colour' first"
            )
        if resume and work.features_file.exists() and _stage_done(work, "grouping", cfg):
            reports["grouping"] = {"skipped": "finished earlier with the same settings"}
        else:
            t0 = time.perf_counter()
            splats = Splats.load(work.splats_file)
            trainer = train_grouping(scene, work, splats, cfg, resume=resume)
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
            _mark_done(work, "grouping", cfg)
    return reports
