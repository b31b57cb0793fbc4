"""``h2g-points demo``: the project's main job on an embedded default (no weights, no network)."""

from __future__ import annotations


def register(sub) -> None:
    from h2g_points.cli import add_config_args

    p = sub.add_parser(
        "demo", help="synthetic scene -> supervision -> training -> export -> renders -> eval -> report"
    )
    p.add_argument("--out", default="h2g_demo", metavar="DIR", help="output folder (default: ./h2g_demo)")
    p.add_argument("--quick", action="store_true", help="a smaller run of one to two minutes (what CI runs)")
    add_config_args(p)
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from h2g_points.cli import config_from_args
    from h2g_points.pipeline_demo import run_demo

    if args.config is None:  # the variant's preset, with --set overrides on top
        args.config = "quick" if args.quick else "demo"
    cfg = config_from_args(args)
    run_demo(args.out, quick=args.quick, cfg=cfg)
    return 0
