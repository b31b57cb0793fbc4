"""Real photos with foreground masks: DTU MVS scan37 (two bricks with tools on them), issue 13.

    h2g-points sfm ../shared/data/dtu37/images /tmp/dtu37_scene          # once, several minutes
    python -m tools.benchmark_dtu --scene /tmp/dtu37_scene --out /tmp/dtu37_run
    python -m tools.benchmark_dtu --scene /tmp/dtu37_scene --out /tmp/dtu37_run2 \\
        --colour-from /tmp/dtu37_run/work --set grouping.iterations=2000   # reuse a colour stage

Runs ``h2g-points run`` on the scene into ``--out`` unless it has finished there (``--colour-from``
copies a finished colour stage of the same scene and settings instead of fitting it again), then
reads the label renders of every exported level (``OUT/renders/<view>/level_<k>.png``) against the
dataset's foreground masks (``--masks``, 255 = bricks and tools):

- ``best_group_iou``: per level, the best over the exported groups of the IoU with the foreground
  mask averaged over all views (one group, the same in every view); the target is >= 0.90 at some
  level;
- ``best_group_inside`` / ``best_group_outside``: that group's pixels inside the masks and outside
  them, over all views, as fractions of the masks' pixels (what the IoU misses, and what it has
  too much);
- ``best_view_iou``: per level, the mean over views of the best group of each view (an upper bound:
  a different group may win in each view);
- ``inside_groups``: per level, the groups that lie inside the foreground (at least 90 % of their
  pixels in the mask) and cover at least 1 % of it, averaged over views -- the foreground coming
  apart into bricks and tools at finer levels.

Prints one JSON document. ``--picture PNG`` draws three views at every level (rows: views, columns:
the photo then the levels, coarse to fine; small); ``--write`` puts the table and the picture into
the "dtu" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DEFAULT_MASKS = REPO.parent / "shared" / "data" / "dtu37" / "masks"
DEFAULT_PICTURE = REPO / "docs" / "pictures" / "dtu37_levels.png"


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def copy_colour_stage(src_work: Path, dst_work: Path) -> None:
    """The fitted splats, checkpoint and the colour stage's 'done' mark of another work folder."""
    from h2g_points.layout import WorkDir

    src, dst = WorkDir(src_work), WorkDir(dst_work)
    if not src.splats_file.exists():
        raise SystemExit(f"--colour-from {src_work}: no fitted splats ({src.splats_file})")
    dst.colour_dir.mkdir(parents=True, exist_ok=True)
    for f in (src.splats_file, src.colour_checkpoint):
        if f.exists() and not (dst.colour_dir / f.name).exists():
            shutil.copyfile(f, dst.colour_dir / f.name)
    meta = json.loads(src.meta_file.read_text()) if src.meta_file.exists() else {}
    if "colour" in meta.get("done", {}):
        dst.update_meta(done={"colour": meta["done"]["colour"]}, colour=meta.get("colour", {}))


def read_mask(folder: Path, stem: str, shape: tuple[int, int]) -> np.ndarray | None:
    import cv2

    f = folder / f"{stem}.png"
    if not f.exists():
        return None
    m = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
    if m.shape != shape:
        m = cv2.resize(m, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return m > 127


def measure(out_dir: Path, masks: Path, levels: int) -> dict:
    """The figures of the module docstring from OUT/renders and the masks."""
    import cv2

    from h2g_points.layout import OutDir

    out = OutDir(out_dir)
    stems = sorted(p.name for p in out.renders_dir.iterdir() if p.is_dir())
    iou_sum: list[dict[int, float]] = [{} for _ in range(levels)]  # per group: sum over views
    # per group, summed over views: its pixels inside the mask, outside it, and the masks' pixels
    held: list[dict[int, list[float]]] = [{} for _ in range(levels)]
    mask_px = 0.0
    best: list[list[float]] = [[] for _ in range(levels)]
    inside: list[list[int]] = [[] for _ in range(levels)]
    n_views = 0
    for stem in stems:
        files = [out.render_label(stem, k) for k in range(levels)]
        if not all(f.exists() for f in files):
            continue
        labs = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.int64) - 1 for f in files]  # -1: none
        mask = read_mask(masks, stem, labs[0].shape)
        if mask is None:
            continue
        n_views += 1
        area = float(mask.sum())
        mask_px += area
        for k, lab in enumerate(labs):
            ids, sizes = np.unique(lab, return_counts=True)
            in_ids, in_counts = np.unique(lab[mask], return_counts=True)
            inter = dict(zip(in_ids.tolist(), in_counts.tolist()))
            b, n_in = 0.0, 0
            for g, sz in zip(ids.tolist(), sizes.tolist()):
                if g < 0:
                    continue
                c = float(inter.get(g, 0))
                iou = c / max(sz + area - c, 1.0)
                iou_sum[k][g] = iou_sum[k].get(g, 0.0) + iou
                h = held[k].setdefault(g, [0.0, 0.0])
                h[0] += c
                h[1] += sz - c
                b = max(b, iou)
                n_in += int(c >= 0.9 * sz and c >= 0.01 * area)
            best[k].append(b)
            inside[k].append(n_in)
    res: dict = {"views": n_views, "levels": {}}
    for k in range(levels):
        g = max(iou_sum[k], key=iou_sum[k].get) if iou_sum[k] else None
        res["levels"][f"level_{k}"] = {
            "best_group_iou": float(iou_sum[k][g] / n_views) if g is not None else 0.0,
            "best_group": g,
            # the best group's pixels inside the masks and outside them, over the masks' pixels
            "best_group_inside": float(held[k][g][0] / mask_px) if g is not None else 0.0,
            "best_group_outside": float(held[k][g][1] / mask_px) if g is not None else 0.0,
            "best_view_iou": float(np.mean(best[k])) if best[k] else 0.0,
            "inside_groups": float(np.mean(inside[k])) if inside[k] else 0.0,
        }
    res["best_group_iou"] = max((v["best_group_iou"] for v in res["levels"].values()), default=0.0)
    return res


def outline(tile: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``tile`` (RGB) with a dark line wherever two pixels of ``labels`` (the label map, resized to
    the tile by nearest neighbour) differ: two groups whose palette colours come close stay apart."""
    import cv2

    lab = cv2.resize(labels, (tile.shape[1], tile.shape[0]), interpolation=cv2.INTER_NEAREST)
    edge = np.zeros(lab.shape, bool)
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[1:, :] |= lab[1:, :] != lab[:-1, :]
    out = tile.copy()
    out[edge] = (out[edge] * 0.25).astype(out.dtype)
    return out


def picture(out_dir: Path, path: Path, stems: list[str], levels: int, tile_width: int = 200) -> Path:
    """Rows: views; columns: the photo, then the overlay of every level (coarse to fine), the groups'
    outlines drawn dark (:func:`outline`)."""
    import cv2

    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.scene import load_scene
    from h2g_points.utils.io import atomic_write_image

    out = OutDir(out_dir)
    scene_dir, _ = (
        out.read_binding() if out.run_json.exists() else (WorkDir(out.root / "work").scene_dir(), None)
    )
    scene = load_scene(scene_dir)
    by_stem = {v.stem: v for v in scene.views}
    rows = []
    for stem in stems:
        photo = by_stem[stem].image
        h = round(photo.shape[0] * tile_width / photo.shape[1])
        tiles = [cv2.resize(photo, (tile_width, h), interpolation=cv2.INTER_AREA)]
        for k in range(levels):
            f = out.render_overlay(stem, k)
            img = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) if f.exists() else np.zeros_like(photo)
            tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
            lab = out.render_label(stem, k)
            if lab.exists():
                tile = outline(tile, cv2.imread(str(lab), cv2.IMREAD_UNCHANGED))
            tiles.append(tile)
        rows.append(
            np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in tiles], 1)
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_image(path, np.concatenate(rows, 0))


def markdown(doc: dict, command: str, picture_rel: str | None) -> str:
    from tools.benchmarks_md import machine_line

    lines = [
        "## Real photos: DTU scan37 (foreground masks)",
        "",
        f"`{command}` on {machine_line()}, {time.strftime('%Y-%m-%d')}.",
        "",
        f"{doc['views']} views; exported levels coarse to fine. Best group: the one exported group "
        "whose IoU with the foreground mask, averaged over all views, is highest (target >= 0.90 at "
        "some level); of the masks / outside them: that group's pixels inside the masks and outside them, "
        "over all views, as fractions of the masks' pixels; best per view: each view's best group (an "
        "upper bound); inside: groups lying "
        "inside the foreground (>= 90 % of their pixels) covering >= 1 % of it, per view.",
        "",
        "| level | best group IoU | best group: of the masks / outside them | best per view | inside groups |",
        "|---|---|---|---|---|",
    ]
    for k, v in doc["levels"].items():
        lines.append(
            f"| {k} | {v['best_group_iou']:.3f} | {v['best_group_inside']:.3f} / {v['best_group_outside']:.3f} | "
            f"{v['best_view_iou']:.3f} | {v['inside_groups']:.1f} |"
        )
    if picture_rel:
        lines += ["", f"![three views at every level]({picture_rel})"]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, required=True, help="the scene made by h2g-points sfm")
    ap.add_argument("--out", type=Path, required=True, help="output folder of the run (made if missing)")
    ap.add_argument("--masks", type=Path, default=DEFAULT_MASKS)
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument(
        "--colour-from", type=Path, default=None, help="a work folder with a finished colour stage"
    )
    ap.add_argument("--picture", type=Path, default=None, help=f"write the picture (e.g. {DEFAULT_PICTURE})")
    ap.add_argument("--views", default="000000,000024,000040", help="views of the picture (stems)")
    ap.add_argument("--write", action="store_true", help="write the 'dtu' section of BENCHMARKS.md")
    args = ap.parse_args()
    os.environ.setdefault("H2G_PROGRESS", "0")
    from h2g_points.config import apply_num_threads, load_config
    from h2g_points.layout import OutDir

    cfg = load_config(args.config, args.set)
    apply_num_threads(cfg)  # also when the run has finished: the machine line names its threads
    out = OutDir(args.out)
    t0 = time.perf_counter()
    if not out.hierarchy_json.exists() or not out.renders_dir.exists():
        from h2g_points.pipeline import run_all

        if args.colour_from:
            copy_colour_stage(args.colour_from, out.root / "work")
        log(f"run: {args.scene} -> {args.out}")
        run_all(args.scene, out.root, cfg)  # resume "auto": a finished stage with the same settings is reused
    levels = len(json.loads(out.hierarchy_json.read_text()).get("levels", [])) or cfg.export.levels
    doc = {"scene": str(args.scene), "out": str(args.out), **measure(out.root, args.masks, levels)}
    meta = out.root / "work" / "meta.json"
    if meta.exists():
        m = json.loads(meta.read_text())
        doc["timings"] = m.get("timings", {})
        sup = m.get("supervision", {})
        doc["supervision"] = {
            k: sup.get(k) for k in ("seconds_per_image", "cues", "mean_leaves", "mean_proposals3d")
        }
    doc["seconds"] = time.perf_counter() - t0
    rel = None
    if args.picture or args.write:
        pic = args.picture or DEFAULT_PICTURE
        picture(out.root, pic, args.views.split(","), levels)
        doc["picture"] = str(pic)
        try:
            rel = pic.resolve().relative_to(REPO).as_posix()
        except ValueError:
            rel = str(pic)
    print(json.dumps(doc, indent=1))
    if args.write:
        from tools.benchmarks_md import update_section

        command = "python -m tools.benchmark_dtu " + shlex.join(sys.argv[1:])
        update_section("dtu", markdown(doc, command, rel))
    return 0


if __name__ == "__main__":
    sys.exit(main())
