"""CLI verbs ``train`` (both training stages) and ``run`` (supervision, training, export, renders)."""

from __future__ import annotations


def register(sub) -> None:
    from h2g_points.cli import add_config_args, add_scene_args

    p = sub.add_parser("train", help="train the colour stage and the hyperbolic grouping stage")
    p.add_argument("scene", metavar="SCENE", help="scene folder (images/ and sparse/0/)")
    p.add_argument("--work", required=True, metavar="WORK", help="work folder (supervision must be there)")
    p.add_argument("--stage", choices=["all", "colour", "grouping"], default="all")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_train)

    p = sub.add_parser("run", help="supervise, train, export and render levels in one go")
    p.add_argument("scene", metavar="SCENE", help="scene folder (images/ and sparse/0/)")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (the work folder is OUT/work)")
    p.add_argument(
        "--resume", action="store_true", help="reuse finished stages and continue from checkpoints"
    )
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_run)


def _train(args) -> int:
    from h2g_points.cli import config_from_args

    cfg = config_from_args(args)
    from h2g_points.train.pipeline import train

    train(args.scene, args.work, cfg, stage=args.stage, resume=args.resume)
    return 0


def _run(args) -> int:
    from h2g_points.cli import config_from_args

    cfg = config_from_args(args)
    from h2g_points.train.pipeline import run_all

    run_all(args.scene, args.out, cfg, resume=args.resume)
    return 0
