"""CLI verbs of the scene stage: ``sfm`` (photos -> COLMAP scene) and ``synth`` (synthetic scenes)."""

from __future__ import annotations

import argparse

from h2g_points.errors import InputError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive size, got {text!r}")
    return w, h


def register(sub) -> None:
    from h2g_points.cli_args import add_config_args

    p = sub.add_parser(
        "sfm",
        help="reconstruct a COLMAP scene from a folder of photos (pycolmap, CPU)",
        description=(
            "SIFT features, matching and incremental mapping with pycolmap on the CPU, then undistortion "
            "into SCENE_DIR/images and SCENE_DIR/sparse/0 (PINHOLE); the estimated model is kept in "
            "SCENE_DIR/distorted/sparse/0 and a summary in SCENE_DIR/sfm.json. The scene is built in a "
            "temporary folder and renamed into place at the end. Seed and threads: --set seed=N, "
            "--set num_threads=N."
        ),
    )
    p.add_argument("photos", metavar="PHOTOS_DIR", help="folder of photos (jpg/png/bmp/tif, sub-folders too)")
    p.add_argument("scene", metavar="SCENE_DIR", help="output scene folder (images/ and sparse/0/)")
    p.add_argument(
        "--matcher",
        choices=["exhaustive", "sequential"],
        default="exhaustive",
        help="exhaustive: every pair (default); sequential: neighbours in name order (videos, long sequences)",
    )
    p.add_argument("--max-side", type=int, default=1600, help="longest image side for feature extraction")
    p.add_argument("--max-features", type=int, default=8192, help="SIFT features per photo at most")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model to estimate")
    p.add_argument("--single-camera", action="store_true", help="all photos share one camera")
    p.add_argument("--overwrite", action="store_true", help="replace an existing reconstruction")
    add_config_args(p)
    p.set_defaults(func=_sfm)

    p = sub.add_parser("synth", help="write a synthetic tabletop scene with a ground-truth hierarchy")
    p.add_argument("scene", metavar="SCENE_DIR")
    p.add_argument("--preset", default="tabletop", help="scene preset: tabletop (default) or cluttered")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--views", type=int, default=None, help="number of views (preset default if omitted)")
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="image size, e.g. 320x240")
    p.add_argument("--no-oracle", action="store_true", help="do not write damaged oracle proposals")
    p.add_argument(
        "--damage",
        type=float,
        default=1.0,
        metavar="FACTOR",
        help="scale the oracle proposals' damage probabilities (0: undamaged ground truth; default 1)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an earlier synthetic scene in SCENE_DIR")
    add_config_args(p)
    p.set_defaults(func=_synth)


def _sfm(args) -> int:
    from h2g_points.cli_args import config_from_args

    cfg = config_from_args(args)
    from h2g_points.scene.sfm import reconstruct

    if args.max_side <= 0:
        raise InputError(f"--max-side: expected a positive number of pixels, got {args.max_side}")
    if args.max_features <= 0:
        raise InputError(f"--max-features: expected a positive number, got {args.max_features}")
    reconstruct(
        args.photos,
        args.scene,
        matcher=args.matcher,
        max_side=args.max_side,
        camera_model=args.camera_model,
        single_camera=args.single_camera,
        overwrite=args.overwrite,
        max_features=args.max_features,
        num_threads=cfg.num_threads if cfg.num_threads > 0 else -1,
        seed=cfg.seed,
    )
    return 0


def _synth(args) -> int:
    from h2g_points.cli_args import config_from_args

    cfg = config_from_args(args)
    from h2g_points.scene.synth import OracleDamage, make_synthetic_scene

    s = make_synthetic_scene(
        args.scene,
        preset=args.preset,
        seed=args.seed,
        views=args.views,
        size=args.size,
        oracle=not args.no_oracle,
        oracle_seed=cfg.seed,
        damage=OracleDamage().scaled(args.damage),
        overwrite=args.overwrite,
    )
    print(
        f"{s.scene_dir}: {s.preset}, {s.views} views {s.width}x{s.height}, {s.points} sparse points "
        f"(mean track {s.mean_track_length:.1f}), nodes per level {s.nodes_per_level}, "
        f"{s.proposals} oracle proposals, {s.seconds:.1f} s"
    )
    return 0
