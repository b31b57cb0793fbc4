"""CLI verb ``train`` (both training stages)."""

from __future__ import annotations


def register(sub) -> None:
    from h2g_points.cli_args import add_config_args, add_resume_args, add_scene_args

    p = sub.add_parser("train", help="train the colour stage and the hyperbolic grouping stage")
    p.add_argument("scene", metavar="SCENE", help="scene folder (images/ and sparse/0/)")
    p.add_argument("--work", required=True, metavar="WORK", help="work folder (supervision must be there)")
    p.add_argument("--stage", choices=["all", "colour", "grouping"], default="all")
    add_resume_args(p)
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_train)


def _train(args) -> int:
    from h2g_points.cli_args import config_from_args, resume_mode

    cfg = config_from_args(args)
    from h2g_points.train.pipeline import train

    train(args.scene, args.work, cfg, stage=args.stage, resume=resume_mode(args))
    return 0
