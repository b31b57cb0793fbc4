"""CLI verb ``eval``: the paper's protocols on an output folder."""

from __future__ import annotations


def register(sub) -> None:
    from h2g_points.cli_args import add_config_args, add_scene_args

    p = sub.add_parser("eval", help="3D Completeness, group recall and 3D point metrics against ground truth")
    p.add_argument("out", metavar="OUT", help="output folder written by 'export'")
    p.add_argument(
        "--gt",
        required=True,
        metavar="GT",
        help="ground truth: a synthetic scene's gt/ folder, or a GARField annotation folder",
    )
    p.add_argument(
        "--transform",
        default=None,
        metavar="FILE",
        help="GARField layout: 4x4 JSON from its camera space to the COLMAP frame",
    )
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_eval)


def _eval(args) -> int:
    from h2g_points.cli_args import config_from_args

    cfg = config_from_args(args)
    from h2g_points.eval.pipeline import evaluate

    evaluate(args.out, args.gt, cfg, transform=args.transform)
    return 0
