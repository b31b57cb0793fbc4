"""Oracle mask proposals: the ground-truth masks of every level of one view, damaged the way real
proposal generators damage them (eroded or dilated borders, splits, merges of touching regions,
missing masks, random over-segmentation), so that the 3D stages can be tested apart from the
quality of the 2D proposals. Deterministic for a given random generator.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from h2g_points.errors import InputError


@dataclass(frozen=True)
class OracleDamage:
    """How much damage the oracle proposals get (probabilities per ground-truth mask)."""

    missing: float = 0.1
    """A ground-truth mask is left out."""
    erode: float = 0.2
    """The mask is eroded by 1..max_radius pixels."""
    dilate: float = 0.2
    """The mask is dilated by 1..max_radius pixels (exclusive with erode)."""
    max_radius: int = 3
    """Largest erosion/dilation radius in pixels."""
    merge: float = 0.1
    """The mask is merged with a touching mask of the same level."""
    split: float = 0.1
    """The mask is cut in two along a random line through its centroid."""
    oversegment: float = 0.15
    """The mask additionally yields 2..5 random fragments (Voronoi cells of random seeds in it)."""
    min_area: int = 16
    """Ground-truth masks and proposals smaller than this many pixels are dropped."""

    PROBABILITIES = ("missing", "erode", "dilate", "merge", "split", "oversegment")

    def validate(self) -> None:
        for name in self.PROBABILITIES:
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"oracle damage '{name}': expected a probability in [0, 1], got {v}")
        if self.erode + self.dilate > 1.0:
            raise InputError(
                f"oracle damage 'erode' + 'dilate': expected at most 1, got {self.erode + self.dilate}"
            )
        if self.max_radius < 1 or self.min_area < 1:
            raise InputError(
                f"oracle damage: expected max_radius >= 1 and min_area >= 1, got {self.max_radius} and {self.min_area}"
            )

    def scaled(self, factor: float) -> OracleDamage:
        """All probabilities times ``factor`` (0: the undamaged ground truth)."""
        if not factor >= 0.0:
            raise InputError(f"--damage: expected a factor >= 0, got {factor}")
        new = {n: min(1.0, getattr(self, n) * factor) for n in self.PROBABILITIES}
        total = new["erode"] + new["dilate"]
        if total > 1.0:
            new["erode"], new["dilate"] = new["erode"] / total, new["dilate"] / total
        return replace(self, **new)

    def todict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def ground_truth_masks(
    label_maps: list[np.ndarray], min_area: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All ground-truth masks of one view: masks bool [G,H,W], node ids [G], levels [G].

    A region that is the same at several levels (a one-part object, the floor) is kept once, at its
    coarsest level.
    """
    masks, ids, levels, seen = [], [], [], set()
    for k, lab in enumerate(label_maps):
        for node in np.unique(lab):
            if node == 0:
                continue
            m = lab == node
            if m.sum() < min_area:
                continue
            key = np.packbits(m).tobytes()
            if key in seen:
                continue
            seen.add(key)
            masks.append(m)
            ids.append(int(node))
            levels.append(k)
    H, W = label_maps[0].shape
    if not masks:
        return np.zeros((0, H, W), bool), np.zeros(0, np.int32), np.zeros(0, np.int32)
    return np.stack(masks), np.array(ids, np.int32), np.array(levels, np.int32)


def _morph(mask: np.ndarray, radius: int, dilate: bool) -> np.ndarray:
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    op = cv2.dilate if dilate else cv2.erode
    return op(mask.astype(np.uint8), k).astype(bool)


def _split(mask: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    ys, xs = np.nonzero(mask)
    cy, cx = ys.mean(), xs.mean()
    a = rng.uniform(0.0, np.pi)
    H, W = mask.shape
    yy, xx = np.mgrid[0:H, 0:W]
    side = (xx - cx) * np.cos(a) + (yy - cy) * np.sin(a) > 0
    return [mask & side, mask & ~side]


def _fragments(mask: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    ys, xs = np.nonzero(mask)
    k = int(rng.integers(2, 6))
    pick = rng.choice(len(ys), size=min(k, len(ys)), replace=False)
    seeds = np.stack([ys[pick], xs[pick]], axis=1).astype(np.float64)
    d2 = (ys[:, None] - seeds[None, :, 0]) ** 2 + (xs[:, None] - seeds[None, :, 1]) ** 2
    owner = d2.argmin(axis=1)
    out = []
    for j in range(len(seeds)):
        m = np.zeros_like(mask)
        m[ys[owner == j], xs[owner == j]] = True
        out.append(m)
    return out


def _touching(masks: np.ndarray, levels: np.ndarray, i: int) -> np.ndarray:
    grown = _morph(masks[i], 1, dilate=True)
    same = np.flatnonzero(levels == levels[i])
    same = same[same != i]
    return same[(masks[same] & grown).reshape(len(same), -1).any(axis=1)] if len(same) else same


def damage_proposals(
    label_maps: list[np.ndarray], damage: OracleDamage, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Damaged proposals of one view from its label maps (one uint16 [H,W] per level).

    Returns masks bool [M,H,W] in random order and, per proposal, the id of the ground-truth node it
    was made from (int32 [M]; for a merge, the first of the two).
    """
    gt, ids, levels = ground_truth_masks(label_maps, damage.min_area)
    out, src = [], []

    def emit(m: np.ndarray, node: int) -> None:
        if m.sum() >= damage.min_area:
            out.append(m)
            src.append(node)

    for i in range(len(gt)):
        u = rng.random(6)
        if u[0] < damage.missing:
            continue
        m = gt[i]
        if u[1] < damage.erode + damage.dilate:
            m = _morph(m, int(rng.integers(1, damage.max_radius + 1)), dilate=u[1] >= damage.erode)
        if u[2] < damage.merge:
            nb = _touching(gt, levels, i)
            if len(nb):
                m = m | gt[int(rng.choice(nb))]
        if m.sum() < damage.min_area:  # eroded away
            pass
        elif u[3] < damage.split:
            for piece in _split(m, rng):
                emit(piece, int(ids[i]))
        else:
            emit(m, int(ids[i]))
        if u[4] < damage.oversegment:
            for piece in _fragments(gt[i], rng):
                emit(piece, int(ids[i]))
    H, W = label_maps[0].shape
    if not out:
        return np.zeros((0, H, W), bool), np.zeros(0, np.int32)
    order = rng.permutation(len(out))
    return np.stack(out)[order], np.array(src, np.int32)[order]
