"""The one command line: ``h2g-points VERB ...``.

Every verb lives next to the code it runs (``h2g_points/<stage>/commands.py``; ``run`` and ``demo``
in ``h2g_points/commands.py``) and registers its parser here through ``register(subparsers)``, with
the shared arguments of :mod:`h2g_points.cli_args`; heavy imports happen inside the handlers so that
``--help`` stays fast. Bad input (:class:`~h2g_points.errors.InputError`) becomes one line on stderr
and exit code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from h2g_points import __version__
from h2g_points.errors import ExtraImportError, InputError, MissingExtraError

COMMAND_MODULES = (
    "h2g_points.scene.commands",  # sfm, synth
    "h2g_points.supervision.commands",  # supervise
    "h2g_points.train.commands",  # train
    "h2g_points.export.commands",  # export, render-levels, view
    "h2g_points.eval.commands",  # eval
    "h2g_points.commands",  # run, demo (the whole pipeline)
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit 2, as argparse does, with our prefix
        self.print_usage(sys.stderr)
        self.exit(2, f"h2g-points: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="h2g-points",
        description=(
            "Hierarchy-aware hyperbolic grouping of Gaussian splat clouds on the CPU: COLMAP scene or "
            "photos in, labelled point clouds at every level of detail out."
        ),
    )
    parser.add_argument("--version", action="version", version=f"h2g-points {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        rc = args.func(args)
    except (InputError, MissingExtraError, ExtraImportError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"h2g-points: error: {msg}", file=sys.stderr)
        if os.environ.get("H2G_DEBUG"):
            raise
        return 2
    except OSError as exc:  # a write or read the stages did not name themselves: still one line
        if os.environ.get("H2G_DEBUG"):
            raise
        print(f"h2g-points: error: {os_error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("h2g-points: interrupted", file=sys.stderr)
        return 130
    from h2g_points.utils.log import flush_notes

    flush_notes()
    return int(rc or 0)


def os_error_line(exc: OSError) -> str:
    """``PATH: reason`` of an OSError (a full disk says "no space left on the device")."""
    import errno

    reason = "no space left on the device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
    where = exc.filename if exc.filename is not None else type(exc).__name__
    return " ".join(f"{where}: {reason}".split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
