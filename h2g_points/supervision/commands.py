"""CLI verb ``supervise``: per-image 2D hierarchy supervision into the work folder."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    from h2g_points.cli_args import add_config_args, add_scene_args

    p = sub.add_parser("supervise", help="2D hierarchy supervision per image: proposals, leaves, trees")
    p.add_argument("scene", metavar="SCENE", help="scene folder (images/ and sparse/0/)")
    p.add_argument("--work", required=True, metavar="WORK", help="work folder (created if missing)")
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_supervise)


def _supervise(args) -> int:
    from h2g_points.cli_args import config_from_args

    cfg = config_from_args(args)
    from h2g_points.supervision.pipeline import supervise_scene

    paths = supervise_scene(args.scene, args.work, cfg)
    print(f"supervision: {len(paths)} images in {Path(args.work) / 'supervision'} (previews in preview/)")
    return 0
