"""Progress bars: tqdm on stderr, silenced with ``H2G_PROGRESS=0``."""

from __future__ import annotations

import os
import sys


def progress(iterable=None, *, total=None, desc=None, leave=True, **kwargs):
    from tqdm.auto import tqdm  # here, so that importing the package's helpers stays light

    from h2g_points.utils.log import flush_notes

    flush_notes()  # a held-back note (the thread count) comes before the bar

    disable = os.environ.get("H2G_PROGRESS", "1") in ("0", "false", "no")
    return tqdm(
        iterable,
        total=total,
        desc=desc,
        leave=leave,
        file=sys.stderr,
        dynamic_ncols=True,
        disable=disable,
        **kwargs,
    )
