"""Arguments that the verbs share (``--config``, ``--set``, the scene shortcuts) and the config they
resolve to. The verbs' modules import this, not :mod:`h2g_points.cli`, which imports them."""

from __future__ import annotations

import argparse

from h2g_points.errors import InputError


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--set KEY=VALUE``, shared by every verb that runs part of the pipeline."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="YAML config (a path, or a preset name: default, demo, quick); missing keys keep defaults",
    )
    parser.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        dest="overrides",
        help="override one config value, e.g. --set grouping.iterations=500 (repeatable)",
    )


def add_resume_args(parser: argparse.ArgumentParser) -> None:
    """``--resume`` and ``--fresh`` of the verbs that train. Without either, a rerun continues from
    the last checkpoint of a stage whose settings and inputs are unchanged, reuses finished stages,
    and restarts (with one log line naming the change) a stage whose settings or inputs changed."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--resume",
        action="store_true",
        help="continue from the checkpoints and reuse finished stages; an error if a setting or input "
        "of a stage changed since (the default restarts that stage)",
    )
    group.add_argument(
        "--fresh", action="store_true", help="start every stage over (checkpoints and outputs are replaced)"
    )


def resume_mode(args: argparse.Namespace) -> str:
    if getattr(args, "fresh", False):
        return "fresh"
    return "resume" if getattr(args, "resume", False) else "auto"


def add_scene_args(parser: argparse.ArgumentParser) -> None:
    """Scene-loading shortcuts for verbs that read a COLMAP scene (they set ``scene.*`` config keys)."""
    parser.add_argument(
        "--skip-missing",
        action="store_true",
        help="go on without images that the COLMAP model lists but images/ lacks (scene.skip_missing)",
    )
    parser.add_argument(
        "--max-side",
        type=int,
        default=None,
        dest="scene_max_side",
        metavar="PX",
        help="resize views so that the longer side is at most PX pixels (scene.max_side)",
    )


def config_from_args(args: argparse.Namespace):
    from h2g_points.config import apply_num_threads, load_config

    overrides = list(getattr(args, "overrides", None) or [])
    if getattr(args, "skip_missing", False):
        overrides.append("scene.skip_missing=true")
    if getattr(args, "scene_max_side", None) is not None:
        if args.scene_max_side < 0:
            raise InputError(f"--max-side: expected a number of pixels >= 0, got {args.scene_max_side}")
        overrides.append(f"scene.max_side={args.scene_max_side}")
    cfg = load_config(getattr(args, "config", None), overrides)
    apply_num_threads(cfg)
    return cfg
