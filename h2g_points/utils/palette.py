"""The one palette: HSV colours, and distinct, stable colours for group ids (the same node has the
same colour at every level; the export, the viewer and the supervision previews use it)."""

from __future__ import annotations

import numpy as np

UNASSIGNED_RGB = (128, 128, 128)
GOLDEN = 0.6180339887498949
"""Hue step between consecutive ids (golden ratio): neighbours land far apart on the colour wheel."""


def group_colors(ids: np.ndarray) -> np.ndarray:
    """uint8 [..., 3] RGB for integer node ids (grey for ids < 0).

    Hues step by the golden ratio, so consecutive ids (siblings are numbered consecutively) are far
    apart on the colour wheel; saturation and value alternate to separate ids whose hues come close.
    """
    ids = np.asarray(ids, np.int64)
    if ids.size > 4096:  # label maps: colour each id of their range once, then look them up
        lo, hi = int(ids.min()), int(ids.max())
        if hi - lo < ids.size:
            return group_colors(np.arange(lo, hi + 1))[ids - lo]
        uniq, inv = np.unique(ids, return_inverse=True)
        return group_colors(uniq)[inv.reshape(ids.shape)]
    h = (ids * GOLDEN + 0.11) % 1.0
    s = np.where(ids % 2 == 0, 0.85, 0.6)
    v = np.where((ids // 2) % 2 == 0, 0.95, 0.75)
    out = hsv_to_rgb(h, s, v)
    out[ids < 0] = UNASSIGNED_RGB
    return out


def hsv_to_rgb(h, s, v) -> np.ndarray:
    """uint8 [..., 3] RGB of hue, saturation and value in [0, 1] (arrays of one shape, or scalars)."""
    h, s, v = np.broadcast_arrays(
        np.asarray(h, np.float64), np.asarray(s, np.float64), np.asarray(v, np.float64)
    )
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    rgb = np.zeros(h.shape + (3,), np.float64)
    for k, (r, g, b) in enumerate(table):
        sel = i == k
        rgb[sel] = np.stack([r[sel], g[sel], b[sel]], axis=-1)
    return np.round(rgb * 255).astype(np.uint8)
