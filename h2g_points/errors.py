"""User-facing errors.

:class:`InputError` is raised for bad input anywhere in the package (a wrong shape, a missing file,
an unknown config key). Its message is one line naming the argument or file, what was expected and
what was found. The CLI turns it into ``h2g-points: error: <message>`` and exit code 2.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: one line naming what, where, expected and found."""


class MissingExtraError(ImportError):
    """An optional dependency is needed for this feature; the message names the extra."""

    def __init__(self, package: str, extra: str, feature: str):
        super().__init__(
            f"{feature} needs the optional package '{package}': install it with "
            f"pip install 'h2g-points[{extra}]' (or pip install {package})"
        )
        self.package = package
        self.extra = extra


def require(module: str, extra: str, feature: str, package: str | None = None):
    """Import an optional module or raise :class:`MissingExtraError` naming the extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        err = MissingExtraError(package or module, extra, feature)
        raise err from exc


class ExtraImportError(ImportError):
    """An optional dependency is installed but cannot be imported (a system library is missing).

    The message is one line: the import error's own message and the package that would fix it.
    """
