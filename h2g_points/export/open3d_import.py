"""The one place that imports open3d (the ``viewer`` extra), with the system libraries it needs.

open3d's wheel links against ``libusb-1.0.so.0``, which is a Debian package (``libusb-1.0-0``), not
a pip one. The ``viewer`` extra therefore installs ``libusb-package`` (a wheel that ships
``libusb-1.0.so``); when the system library cannot be loaded, :func:`preload_libusb` loads that copy
with ``RTLD_GLOBAL`` before ``import open3d``, and the dynamic linker then resolves open3d's
``libusb-1.0.so.0`` to it (same soname).

Any other import failure is reported in one line with the import error's own message and the Debian
package that provides the missing library (``libgl1``, ``libegl1``, ...):
:class:`~h2g_points.errors.ExtraImportError`, which the CLI prints with exit code 2. Only an
open3d that is not installed at all gives the advice to install the extra.
"""

from __future__ import annotations

import ctypes
import importlib
import re

from h2g_points.errors import ExtraImportError, MissingExtraError

LIBUSB_SONAME = "libusb-1.0.so.0"

# shared libraries open3d 0.18-0.20 needs from the system (readelf -d), and the Debian package of each
DEBIAN_PACKAGES = {
    "libusb-1.0.so.0": "libusb-1.0-0",
    "libGL.so.1": "libgl1",
    "libEGL.so.1": "libegl1",
    "libOpenGL.so.0": "libopengl0",
    "libGLX.so.0": "libglx0",
    "libX11.so.6": "libx11-6",
    "libXext.so.6": "libxext6",
    "libXrender.so.1": "libxrender1",
    "libXi.so.6": "libxi6",
    "libXrandr.so.2": "libxrandr2",
    "libXcursor.so.1": "libxcursor1",
    "libXinerama.so.1": "libxinerama1",
    "libXxf86vm.so.1": "libxxf86vm1",
    "libxcb.so.1": "libxcb1",
    "libudev.so.1": "libudev1",
    "libidn2.so.0": "libidn2-0",
    "libgomp.so.1": "libgomp1",
    "libstdc++.so.6": "libstdc++6",
    "libgcc_s.so.1": "libgcc-s1",
    "libc++.so.1": "libc++1",
    "libc++abi.so.1": "libc++abi1",
    "libtbb.so.12": "libtbb12",
    "libvulkan.so.1": "libvulkan1",
}
_LIBRARY = re.compile(r"(lib[A-Za-z0-9_+.-]*?\.so(?:\.\d+)*)")

_preloaded: list[str] = []  # the libusb file loaded by preload_libusb, once per process


def _load(name: str, mode: int = ctypes.DEFAULT_MODE):
    """``ctypes.CDLL`` (a function of its own, so that tests can make a library 'missing')."""
    return ctypes.CDLL(name, mode=mode)


def preload_libusb() -> str | None:
    """Make ``libusb-1.0.so.0`` loadable for open3d; returns the file loaded from ``libusb-package``.

    Returns None when the system library loads (nothing to do) or when ``libusb-package`` is not
    installed or holds no library (open3d's import then names the missing library).
    """
    if _preloaded:
        return _preloaded[0]
    try:
        _load(LIBUSB_SONAME)
        return None
    except OSError:
        pass
    try:
        import libusb_package
    except ImportError:
        return None
    path = libusb_package.get_library_path()
    if path is None:
        return None
    _load(str(path), mode=ctypes.RTLD_GLOBAL)
    _preloaded.append(str(path))
    return str(path)


def explain_import_error(exc: BaseException, feature: str) -> str:
    """One line: the import error's own message and what would fix it."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    found = _LIBRARY.search(text)
    lib = found.group(1) if found else None
    if lib == LIBUSB_SONAME:
        fix = (
            "pip install libusb-package (part of the viewer extra) or apt-get install libusb-1.0-0 "
            "(Debian/Ubuntu)"
        )
    elif lib in DEBIAN_PACKAGES:
        fix = f"apt-get install {DEBIAN_PACKAGES[lib]} (Debian/Ubuntu)"
    elif lib:
        fix = f"install the system package that provides {lib} (Debian: apt-file search {lib})"
    else:
        fix = "reinstall it with pip install --force-reinstall 'h2g-points[viewer]'"
    return f"{feature}: open3d is installed but cannot be imported ({text}); fix: {fix}"


def _import():
    return importlib.import_module("open3d")


def import_open3d(feature: str = "h2g-points view"):
    """``import open3d`` with libusb preloaded where needed (see the module doc).

    Raises :class:`~h2g_points.errors.MissingExtraError` when open3d is not installed, and
    :class:`~h2g_points.errors.ExtraImportError` (one line: the cause and the fix) when it is
    installed but cannot be imported.
    """
    try:
        preload_libusb()
    except OSError:  # a damaged libusb-package file: open3d's own import error says the rest
        pass
    try:
        return _import()
    except ModuleNotFoundError as exc:
        if exc.name == "open3d":
            raise MissingExtraError("open3d", "viewer", feature) from exc
        raise ExtraImportError(explain_import_error(exc, feature)) from exc
    except (ImportError, OSError) as exc:
        raise ExtraImportError(explain_import_error(exc, feature)) from exc
