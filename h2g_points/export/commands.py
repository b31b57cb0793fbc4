"""CLI verbs ``export``, ``render-levels`` and ``view``."""

from __future__ import annotations

from h2g_points.errors import InputError


def register(sub) -> None:
    from h2g_points.cli_args import add_config_args, add_scene_args

    p = sub.add_parser("export", help="features -> hierarchy of groups -> labelled per-level PLY files")
    p.add_argument("work", metavar="WORK", help="work folder of a trained scene")
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (files go to OUT/export/)")
    p.add_argument(
        "--levels", type=int, default=None, metavar="L", help="number of named levels (config export.levels)"
    )
    add_config_args(p)
    p.set_defaults(func=_export)

    p = sub.add_parser(
        "render-levels", help="per-view label maps of every level, rendered through the splats"
    )
    p.add_argument("out", metavar="OUT", help="output folder written by 'export'")
    p.add_argument("--views", choices=["all", "held-out", "train"], default="all")
    add_config_args(p)
    add_scene_args(p)
    p.set_defaults(func=_render_levels)

    p = sub.add_parser(
        "view", help="look at the labelled cloud: open3d window, screenshot or turntable pictures"
    )
    p.add_argument("out", metavar="OUT", help="output folder written by 'export'")
    p.add_argument("--level", type=int, default=0, metavar="L", help="level shown first (-1: RGB)")
    p.add_argument(
        "--screenshot", metavar="FILE.png", default=None, help="render one picture offscreen and exit"
    )
    p.add_argument(
        "--turntable",
        metavar="DIR",
        default=None,
        help="write pictures on an orbit around the scene to DIR/frame_000.png .. and exit",
    )
    p.add_argument("--frames", type=int, default=24, metavar="N", help="turntable pictures (default 24)")
    p.add_argument("--size", default=None, metavar="WxH", help="picture size (1024x768; turntable 640x480)")
    p.add_argument(
        "--renderer",
        choices=["splats", "open3d"],
        default="splats",
        help="screenshot renderer: the CPU rasteriser draws the splats (default); open3d draws points "
        "offscreen (falls back to splats where it cannot)",
    )
    p.add_argument(
        "--show-floaters",
        action="store_true",
        help="draw the splats that no training view sees (hidden in pictures by default)",
    )
    p.set_defaults(func=_view)


def _export(args) -> int:
    from h2g_points.cli_args import config_from_args

    cfg = config_from_args(args)
    from h2g_points.export.pipeline import export_work

    if args.levels is not None:
        if args.levels < 1:
            raise InputError(f"--levels: expected a positive number of levels, got {args.levels}")
        cfg.export.levels = args.levels
    export_work(args.work, args.out, cfg)
    return 0


def _render_levels(args) -> int:
    from h2g_points.cli_args import config_from_args

    cfg = config_from_args(args)
    from h2g_points.export.renders import render_levels

    render_levels(args.out, cfg, views=args.views)
    return 0


def _view(args) -> int:
    from h2g_points.export.viewer import view

    size = args.size or ("640x480" if args.turntable else "1024x768")
    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise InputError(f"--size: expected WIDTHxHEIGHT such as 1024x768, got {size!r}") from None
    view(
        args.out,
        level=args.level,
        screenshot=args.screenshot,
        size=(w, h),
        turntable_dir=args.turntable,
        frames=args.frames,
        renderer=args.renderer,
        show_floaters=args.show_floaters,
    )
    return 0
