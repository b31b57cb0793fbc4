"""One-line notes to the user on stderr (what a stage chose or fell back to), silenced with
``H2G_QUIET=1``. Progress bars are :mod:`h2g_points.utils.progress`; errors are
:class:`h2g_points.errors.InputError`."""

from __future__ import annotations

import os
import sys


def note(message: str) -> None:
    """Print ``h2g-points: <message>`` on one line of stderr."""
    if os.environ.get("H2G_QUIET", "0") in ("1", "true", "yes"):
        return
    print(f"h2g-points: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
