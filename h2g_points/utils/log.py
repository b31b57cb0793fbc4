"""One-line notes to the user on stderr (what a stage chose or fell back to), silenced with
``H2G_QUIET=1``. Progress bars are :mod:`h2g_points.utils.progress`; errors are
:class:`h2g_points.errors.InputError`."""

from __future__ import annotations

import os
import sys

_PENDING: list[str] = []  # notes held back until the work starts (see note_later)


def note(message: str) -> None:
    """Print ``h2g-points: <message>`` on one line of stderr (after any held-back note)."""
    flush_notes()
    _print(message)


def note_later(message: str) -> None:
    """Hold ``message`` back until the next :func:`note` or progress bar (a later held-back note
    replaces it), so that a command that stops at a bad input still prints its error as its only
    line."""
    _PENDING[:] = [message]


def flush_notes() -> None:
    """Print the held-back note, if any."""
    while _PENDING:
        _print(_PENDING.pop(0))


def _print(message: str) -> None:
    if os.environ.get("H2G_QUIET", "0") in ("1", "true", "yes"):
        return
    print(f"h2g-points: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
