"""Deliberate file writing: everything goes to a temporary name in the same folder and is renamed
into place, so a crash never leaves half a file under the final name.

- Files: :func:`atomic_path` (and the writers built on it) write ``.<stem>.<pid>.tmp<suffix>`` and
  rename it; :func:`remove_stale_tmp` removes those of killed processes (a dead pid).
- Folders written as a unit: :func:`staging_dir` makes ``.<name>.<tag>-<pid>.tmp`` beside the final
  folder, the stage writes everything into it and :func:`swap_in` exchanges it with the final folder
  by renames (``renameat2(RENAME_EXCHANGE)`` where the kernel has it, else two renames), so that a
  reader sees the old unit or the new one, never a mix.
- Write errors are input errors: an ``OSError`` while writing becomes an
  :class:`~h2g_points.errors.InputError` of one line naming the path (:func:`write_error`; a full disk
  names the folder and says "no space left"); :func:`check_writable` checks before the heavy work
  that an output folder can be created and written, without creating it.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import io
import json
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from h2g_points.errors import InputError

_TMP_FILE = re.compile(r"^\..+\.(\d+)\.tmp(\.[^.]*)?$")
_NO_SPACE = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))
_NOT_ALLOWED = (errno.EACCES, errno.EPERM, errno.EROFS)


def _tmp_name(path: Path) -> Path:
    # keep the suffix so that writers which infer the format from it (cv2, plyfile) still work
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


_STAGING = re.compile(r"^\.(.+)\.[a-z]+-\d+\.tmp$")


def user_path(path: str | os.PathLike) -> Path:
    """``path`` with a staging folder (``.export.new-<pid>.tmp``) named as the folder it becomes."""
    parts = [(_STAGING.match(p).group(1) if _STAGING.match(p) else p) for p in Path(path).parts]
    return Path(*parts) if parts else Path(path)


def write_error(path: str | os.PathLike, exc: OSError) -> InputError:
    """The one-line :class:`InputError` for an ``OSError`` met while writing ``path``."""
    path = user_path(path)
    if exc.errno in _NO_SPACE:
        return InputError(f"{path.parent}: no space left on the device (while writing {path.name})")
    if exc.errno in _NOT_ALLOWED:
        return InputError(f"{path}: cannot write here ({exc.strerror}); choose a folder you can write to")
    if isinstance(exc, (NotADirectoryError, FileExistsError)):
        return InputError(f"{path}: cannot write, a file is in the way of a folder ({exc.strerror})")
    return InputError(f"{path}: cannot write ({exc.strerror or exc})")


def make_dirs(folder: str | os.PathLike) -> Path:
    """``mkdir -p folder``; a file in the way or a folder that cannot be made is an :class:`InputError`."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(f"{folder}: expected a folder, found a file") from None
    except OSError as exc:
        raise write_error(folder, exc) from None
    return folder


def check_writable(folder: str | os.PathLike, what: str = "output folder") -> Path:
    """Check that ``folder`` can be created and written (a file is created and removed in it, or in
    its nearest existing parent when it does not exist yet: nothing is left behind)."""
    folder = Path(folder)
    probe_in = folder
    while not probe_in.exists() and not probe_in.is_symlink():
        if probe_in.parent == probe_in:
            break
        probe_in = probe_in.parent
    if probe_in.exists() and not probe_in.is_dir():
        where = "" if probe_in == folder else f" ({probe_in} is a file)"
        article = "an" if what[:1] in "aeiou" else "a"
        raise InputError(f"{folder}: expected {article} {what}, found a file{where}")
    probe = probe_in / f".h2g-write-probe.{os.getpid()}.tmp"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except FileExistsError:  # our own probe, left by an earlier check of this process
        with contextlib.suppress(OSError):
            os.unlink(probe)
    except OSError as exc:
        if exc.errno in _NO_SPACE:
            raise InputError(f"{folder}: no space left on the device") from None
        reason = exc.strerror or str(exc)
        where = "" if probe_in == folder else f" (in {probe_in})"
        raise InputError(
            f"{folder}: cannot create or write the {what}{where}: {reason}; choose a folder you can write to"
        ) from None
    return folder


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def remove_stale_tmp(folder: str | os.PathLike, recursive: bool = False) -> int:
    """Remove the temporary files (``.<stem>.<pid>.tmp<suffix>``) that killed processes left in
    ``folder`` (and its sub-folders with ``recursive``); returns how many were removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    removed = 0
    walk = os.walk(folder) if recursive else [(str(folder), [], os.listdir(folder))]
    for root, _dirs, files in walk:
        for name in files:
            m = _TMP_FILE.match(name)
            if m and not _pid_alive(int(m.group(1))) and os.path.isfile(os.path.join(root, name)):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(root, name))
                    removed += 1
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    On an exception the temporary file is removed and ``path`` is left as it was; an ``OSError``
    (a full disk, a read-only folder) becomes an :class:`InputError` naming the path.
    """
    path = Path(path)
    make_dirs(path.parent)
    tmp = _tmp_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(path, exc) from None
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        _write_file(tmp, data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(obj: Any):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def atomic_savez(path: str | os.PathLike, compressed: bool = True, **arrays: Any) -> Path:
    """``np.savez(_compressed)`` written atomically (the file name keeps its ``.npz``)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of an .npz file (no pickles), read through a file handle that is closed even when
    the file is damaged (``np.load`` on a path leaks it then); a damaged file raises as numpy does."""
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def atomic_torch_save(path: str | os.PathLike, obj: Any) -> Path:
    """``torch.save`` written atomically: serialised in memory first, so that a full disk is an
    ``OSError`` of the file write (torch's own writer reports it as a RuntimeError)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_write_image(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an image with OpenCV (uint8 RGB/gray, or uint16 gray for label maps) atomically.

    ``image`` is RGB for 3-channel input (converted to OpenCV's BGR here).
    """
    import cv2

    path = Path(path)
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    ok, data = cv2.imencode(path.suffix or ".png", np.ascontiguousarray(img))
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode an image of shape {img.shape} and dtype {img.dtype}")
    return atomic_write_bytes(path, data.tobytes())


# ----------------------------------------------------------------------------------------------
# folders written as a unit


def _staging_prefix(final: Path, tag: str) -> str:
    return f".{final.name}.{tag}-"


def staging_dir(final: str | os.PathLike, tag: str = "new") -> Path:
    """A new empty folder ``.<name>.<tag>-<pid>.tmp`` beside ``final`` (the stale ones of killed
    processes are removed first); write the unit there, then :func:`swap_in` it."""
    final = Path(final)
    make_dirs(final.parent)
    remove_stale_staging(final)
    tmp = final.parent / f"{_staging_prefix(final, tag)}{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
    except OSError as exc:
        raise write_error(tmp, exc) from None
    return tmp


def remove_stale_staging(final: str | os.PathLike) -> int:
    """Remove the staging folders of ``final`` (any tag) that killed processes left; how many."""
    final = Path(final)
    if not final.parent.is_dir():
        return 0
    pat = re.compile(rf"^\.{re.escape(final.name)}\.[a-z]+-(\d+)\.tmp$")
    removed = 0
    for p in final.parent.iterdir():
        m = pat.match(p.name)
        if m and not _pid_alive(int(m.group(1))):
            shutil.rmtree(p, ignore_errors=True)
            removed += 1
    return removed


def _rename_exchange(a: Path, b: Path) -> bool:
    """Atomically exchange two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def swap_in(new: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Put the finished folder ``new`` in the place of ``final`` (a folder or nothing) by renames and
    remove the old one; readers see the old folder or the new one, never a mix."""
    new, final = Path(new), Path(final)
    try:
        if final.exists() and not final.is_dir():
            raise InputError(f"{final}: expected a folder, found a file")
        if not final.exists():
            os.rename(new, final)
            return final
        if _rename_exchange(new, final):  # `new` now holds the old folder
            shutil.rmtree(new, ignore_errors=True)
            return final
        old = final.parent / f"{_staging_prefix(final, 'old')}{os.getpid()}.tmp"
        os.rename(final, old)
        os.rename(new, final)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        raise write_error(final, exc) from None
    return final


def link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Hard-link ``src`` to ``dst`` (a unit reusing a file of the unit it replaces), else copy it."""
    src, dst = Path(src), Path(dst)
    make_dirs(dst.parent)
    try:
        try:
            os.link(src, dst)
        except OSError as exc:
            if exc.errno in _NO_SPACE:
                raise
            shutil.copyfile(src, dst)
    except OSError as exc:
        raise write_error(dst, exc) from None


# ----------------------------------------------------------------------------------------------
# hashing


def settings_hash(settings: Any) -> str:
    """A short stable hash of JSON-serialisable settings (used to decide whether a cache is valid)."""
    blob = json.dumps(settings, sort_keys=True, default=_json_default).encode("utf-8")
    return hashlib.sha256(blob).hexdigest()[:16]


def array_digest(*arrays: Any) -> str:
    """A short content hash of arrays (dtype, shape and bytes of each): the id of a stage's output."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def file_digest(path: str | os.PathLike) -> str:
    """A short hash of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]
