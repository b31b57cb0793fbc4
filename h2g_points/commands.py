"""CLI verbs of the whole pipeline (:mod:`h2g_points.pipeline`): ``run`` (supervision, training,
export and label renders of a scene) and ``demo`` (the main job on an embedded synthetic scene)."""

from __future__ import annotations


def register(sub) -> None:
    from h2g_points.cli_args import add_config_args, add_resume_args, add_scene_args

    p = sub.add_parser("run", help="supervise, train, export and render levels in one go")
    p.add_argument("scene", metavar="SCENE", help="scene folder (images/ and sparse/0/)")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (the work folder is OUT/work)")
    add_resume_args(p)
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_run)

    p = sub.add_parser(
        "demo", help="synthetic scene -> supervision -> training -> export -> renders -> eval -> report"
    )
    p.add_argument("--out", default="h2g_demo", metavar="DIR", help="output folder (default: ./h2g_demo)")
    p.add_argument("--quick", action="store_true", help="a smaller run of one to two minutes (what CI runs)")
    add_config_args(p)
    p.set_defaults(func=_demo)


def _run(args) -> int:
    from h2g_points.cli_args import config_from_args, resume_mode

    cfg = config_from_args(args)
    from h2g_points.pipeline import run_all

    run_all(args.scene, args.out, cfg, resume=resume_mode(args))
    return 0


def _demo(args) -> int:
    from h2g_points.cli_args import config_from_args
    from h2g_points.pipeline import run_demo

    if args.config is None:  # the variant's preset, with --set overrides on top
        args.config = "quick" if args.quick else "demo"
    cfg = config_from_args(args)
    run_demo(args.out, quick=args.quick, cfg=cfg)
    return 0
