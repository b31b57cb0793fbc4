"""A picture of a few views at every exported level of a finished run (for BENCHMARKS.md).

    python -m tools.level_pictures OUT --views 1,20,40 --png docs/pictures/tumbler_levels.png

Rows: the views; columns: the photo, then the label overlay of every level (``OUT/renders``, written
by ``h2g-points run`` or ``render-levels``), coarse to fine, each ``--width`` pixels wide. Prints the
path as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="output folder of a run (with renders/)")
    ap.add_argument("--views", required=True, help="comma-separated view stems")
    ap.add_argument("--png", type=Path, required=True)
    ap.add_argument("--width", type=int, default=200)
    args = ap.parse_args()
    from h2g_points.layout import OutDir
    from tools.benchmark_dtu import picture

    out = OutDir(args.out)
    levels = len(json.loads(out.hierarchy_json.read_text()).get("levels", []))
    path = picture(out.root, args.png, args.views.split(","), levels, tile_width=args.width)
    print(json.dumps({"picture": str(path), "levels": levels, "views": args.views.split(",")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
