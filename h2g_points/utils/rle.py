"""COCO run-length encoding of boolean masks (the mask API's compressed strings and count lists).

Shared by the ``folder`` proposals (SAM's output records) and the GARField annotation reader/writer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from h2g_points.errors import InputError

__all__ = ["rle_decode", "rle_encode", "mask_to_counts", "counts_to_string", "string_to_counts"]


def rle_encode(mask: np.ndarray) -> dict:
    """COCO RLE of a boolean mask [H, W]: ``{"size": [h, w], "counts": str}`` (compressed string)."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise InputError(f"mask: expected [H, W], got shape {list(m.shape)}")
    return {"size": [int(m.shape[0]), int(m.shape[1])], "counts": counts_to_string(mask_to_counts(m))}


def mask_to_counts(m: np.ndarray) -> list[int]:
    flat = m.T.ravel().astype(np.int8)  # column-major, as the COCO mask API
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        counts = [0] + counts  # counts start with a run of zeros
    return [int(c) for c in counts]


def counts_to_string(counts: Sequence[int]) -> str:
    """The COCO mask API's compressed counts (``rleToString``: LEB128-like, 5 bits a char, offset 48,
    each count after the third stored as the difference to the count two before)."""
    out = []
    for i, c in enumerate(counts):
        x = int(c) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5
            more = (x != -1) if (ch & 0x10) else (x != 0)
            if more:
                ch |= 0x20
            out.append(chr(ch + 48))
    return "".join(out)


def string_to_counts(s: str) -> list[int]:
    """Inverse of :func:`counts_to_string` (``rleFrString``)."""
    counts: list[int] = []
    p = 0
    n = len(s)
    while p < n:
        x = 0
        k = 0
        more = True
        while more:
            if p >= n:
                raise ValueError("truncated RLE string")
            ch = ord(s[p]) - 48
            if not 0 <= ch < 64:
                raise ValueError(f"character {s[p]!r} outside the RLE alphabet")
            x |= (ch & 0x1F) << (5 * k)
            more = bool(ch & 0x20)
            p += 1
            k += 1
            if not more and (ch & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_decode(rle: dict, where: str = "segmentation") -> np.ndarray:
    """Boolean mask [h, w] of a COCO RLE (compressed string or uncompressed list of counts)."""
    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
        if isinstance(counts, (bytes, bytearray)):
            counts = counts.decode("ascii")
        counts = string_to_counts(counts) if isinstance(counts, str) else [int(c) for c in counts]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: expected COCO RLE {{'size': [h, w], 'counts': ...}}: {exc}") from None
    c = np.asarray(counts, dtype=np.int64)
    if np.any(c < 0) or int(c.sum()) != h * w:
        raise InputError(f"{where}: RLE counts sum to {int(c.sum())}, expected h*w = {h * w}")
    values = np.zeros(c.size, dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, c)
    return flat.reshape(w, h).T.copy()
