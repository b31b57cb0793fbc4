"""Overlapping mask proposals -> non-overlapping leaf masks with unique ancestor paths (Sec. 3.1, app. A).

Masks are sorted by area; each gets as parent the smallest larger proposal that contains more than
``containment`` of it, and masks without a parent are roots (:func:`containment_parents`). Every
pixel goes to the smallest mask covering it; each leaf is then closed morphologically (filling only
unlabeled pixels) and its connected components smaller than ``min_leaf_area`` are dropped. A leaf is
the cleaned pixel set of one mask, so its ancestor path is that mask's chain of containment parents.

Proposals are held as a :class:`ProposalSet`: a map of *cells* (pixels sharing exactly the same
set of covering masks) and a boolean membership matrix [M, C]. Areas and pairwise intersections are
then sums over cells rather than over pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from h2g_points.errors import InputError


@dataclass
class ProposalSet:
    """Mask proposals over an image of size (H, W) in the compact cell form."""

    cells: np.ndarray  # int32 [H, W], cell id of every pixel (-1: no cell)
    members: np.ndarray  # bool [M, C], members[m, c]: mask m covers cell c

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.cells.shape[0]), int(self.cells.shape[1])

    @property
    def n_masks(self) -> int:
        return int(self.members.shape[0])

    def cell_areas(self) -> np.ndarray:
        c = self.cells.ravel()
        return np.bincount(c[c >= 0], minlength=self.members.shape[1]).astype(np.int64)

    def masks(self) -> np.ndarray:
        """bool [M, H, W] dense masks."""
        out = np.zeros((self.n_masks, *self.shape), dtype=bool)
        inside = self.cells >= 0
        for m in range(self.n_masks):
            out[m][inside] = self.members[m][self.cells[inside]]
        return out

    def concat(self, other: ProposalSet) -> ProposalSet:
        """The masks of ``self`` then those of ``other`` (same image size) in one set."""
        if other.shape != self.shape:
            raise InputError(f"proposals: cannot join masks of size {other.shape} to {self.shape}")
        a = self.cells.ravel().astype(np.int64)
        b = other.cells.ravel().astype(np.int64)
        cb = other.members.shape[1] + 1
        uk, inv = np.unique((a + 1) * cb + (b + 1), return_inverse=True)
        ua, ub = uk // cb - 1, uk % cb - 1
        Ma, Mb = self.n_masks, other.n_masks
        members = np.zeros((Ma + Mb, uk.size), dtype=bool)
        members[:Ma, ua >= 0] = self.members[:, ua[ua >= 0]]
        members[Ma:, ub >= 0] = other.members[:, ub[ub >= 0]]
        cells = inv.reshape(-1).astype(np.int64)
        empty = ~members.any(axis=0)
        if empty.any():
            remap = np.cumsum(~empty) - 1
            remap[empty] = -1
            cells = remap[cells]
            members = members[:, ~empty]
        return ProposalSet(cells.reshape(self.shape).astype(np.int32), members)

    def subset(self, keep: np.ndarray) -> ProposalSet:
        """Only the masks ``keep`` (bool [M] or indices); cells no mask covers any more become -1."""
        members = self.members[keep]
        covered = members.any(axis=0)
        remap = np.cumsum(covered) - 1
        remap[~covered] = -1
        cells = (
            np.where(self.cells >= 0, remap[np.maximum(self.cells, 0)], -1) if covered.size else self.cells
        )
        return ProposalSet(np.asarray(cells, np.int32), members[:, covered])

    @classmethod
    def from_masks(cls, masks: np.ndarray) -> ProposalSet:
        """Cells of a dense stack ``masks`` bool [M, H, W] (pixels with the same set of masks)."""
        masks = np.asarray(masks)
        if masks.ndim != 3:
            raise InputError(f"masks: expected a stack [M, H, W], got shape {masks.shape}")
        M, H, W = masks.shape
        if M == 0:
            return cls(np.full((H, W), -1, np.int32), np.zeros((0, 0), dtype=bool))
        packed = np.packbits(masks.reshape(M, -1).astype(bool), axis=0)  # [ceil(M/8), HW]
        pad = (-packed.shape[0]) % 8
        if pad:
            packed = np.concatenate([packed, np.zeros((pad, packed.shape[1]), np.uint8)])
        words = np.ascontiguousarray(packed.T).view(np.uint64)  # [HW, nwords]
        # one 64-bit key per pixel (a hash of its words), checked exactly below
        key = np.zeros(words.shape[0], dtype=np.uint64)
        for k in range(words.shape[1]):
            key = (key * np.uint64(0x9E3779B97F4A7C15)) ^ words[:, k] ^ (words[:, k] >> np.uint64(29))
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        if not np.array_equal(words[first][inverse], words):  # hash collision: the exact way
            _, first, inverse = np.unique(words, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        flat = masks.reshape(M, -1)
        members = flat[:, first].astype(bool)  # [M, C]
        cells = inverse.astype(np.int32)
        empty = ~members.any(axis=0)  # the cell covered by no mask
        if empty.any():
            remap = np.cumsum(~empty) - 1
            remap[empty] = -1
            cells = remap[cells].astype(np.int32)
            members = members[:, ~empty]
        return cls(cells.reshape(H, W), members)


@dataclass
class LeafSet:
    """Leaves of one image and the proposal forest above them."""

    labels: np.ndarray  # int32 [H, W], -1 unlabeled, leaves 0..L-1
    leaf_mask: np.ndarray  # int64 [L], the proposal each leaf came from
    mask_parents: np.ndarray  # int64 [M], containment parent of every proposal (-1: root)
    mask_areas: np.ndarray  # int64 [M]

    @property
    def n_leaves(self) -> int:
        return int(self.leaf_mask.shape[0])

    def mask_roots(self) -> np.ndarray:
        """Root proposal of every proposal."""
        root = np.arange(self.mask_parents.shape[0])
        for m in range(root.shape[0]):
            r = m
            while self.mask_parents[r] >= 0:
                r = self.mask_parents[r]
            root[m] = r
        return root


def area_order(areas: np.ndarray) -> np.ndarray:
    """Masks from the smallest to the largest (ties: the lower index first)."""
    return np.lexsort((np.arange(areas.shape[0]), areas))


def containment_parents(areas: np.ndarray, inter: np.ndarray, containment: float) -> np.ndarray:
    """Parent of every mask: the smallest larger mask j with |i & j| / |i| > containment (-1: none).

    ``areas`` [M], ``inter`` [M, M] pairwise intersection areas. "Larger" follows the area order
    (ties broken by index), so the relation is acyclic.
    """
    M = areas.shape[0]
    order = area_order(areas)
    rank = np.empty(M, dtype=np.int64)
    rank[order] = np.arange(M)
    ratio = inter / np.maximum(areas, 1)[:, None]
    cand = (ratio > containment) & (rank[None, :] > rank[:, None])
    big = np.where(cand, rank[None, :], M)
    best = big.min(axis=1)
    return np.where(best < M, order[np.minimum(best, M - 1)], -1).astype(np.int64)


def build_leaves(
    proposals: ProposalSet,
    containment: float = 0.8,
    closing_kernel: int = 5,
    min_leaf_area: int = 64,
) -> LeafSet:
    """Leaves and proposal forest of one image (see the module docstring)."""
    H, W = proposals.shape
    A = proposals.members.astype(np.float64)  # [M, C]
    counts = proposals.cell_areas().astype(np.float64)
    areas = (A @ counts).astype(np.int64)
    keep = areas > 0
    if not keep.all():  # masks without pixels take no part
        proposals = ProposalSet(proposals.cells, proposals.members[keep])
        A, areas = A[keep], areas[keep]
    M = A.shape[0]
    if M == 0:
        return LeafSet(np.full((H, W), -1, np.int32), np.zeros(0, np.int64), np.zeros(0, np.int64), areas)
    inter = (A * counts[None, :]) @ A.T
    parents = containment_parents(areas, inter, containment)

    # every cell goes to the smallest mask covering it
    order = area_order(areas)
    rank = np.empty(M, dtype=np.int64)
    rank[order] = np.arange(M)
    ranked = np.where(proposals.members, rank[:, None], M)  # [M, C]
    best = ranked.min(axis=0)
    owner = np.where(best < M, order[np.minimum(best, M - 1)], -1)  # cells of no mask: -1
    lab = np.full(H * W, -1, dtype=np.int64)
    c = proposals.cells.ravel()
    lab[c >= 0] = owner[c[c >= 0]]
    lab = lab.reshape(H, W)

    if closing_kernel > 1:
        lab = _close_labels(lab, closing_kernel, order)
    lab = _drop_small_components(lab, min_leaf_area)

    present = np.unique(lab[lab >= 0])
    remap = np.full(M, -1, dtype=np.int64)
    remap[present] = np.arange(present.shape[0])
    labels = np.where(lab >= 0, remap[np.maximum(lab, 0)], -1).astype(np.int32)
    return LeafSet(labels, present.astype(np.int64), parents, areas)


def _close_labels(lab: np.ndarray, k: int, order: np.ndarray) -> np.ndarray:
    """Close every label's region (small masks first); closed pixels only fill unlabeled ones."""
    H, W = lab.shape
    if not (lab < 0).any():
        return lab
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    r = k // 2 + 1
    lab = lab.copy()
    ids = np.unique(lab[lab >= 0])
    present = np.zeros(order.shape[0], dtype=bool)
    present[ids] = True
    boxes = _bounding_boxes(lab, order.shape[0])
    for m in order[present[order]]:
        y0, y1, x0, x1 = boxes[m]
        y0, x0 = max(y0 - r, 0), max(x0 - r, 0)
        y1, x1 = min(y1 + r, H), min(x1 + r, W)
        crop = lab[y0:y1, x0:x1]
        free = crop < 0
        if not free.any():
            continue
        region = (crop == m).astype(np.uint8)
        closed = cv2.morphologyEx(
            region, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0
        )
        crop[(closed > 0) & free] = m
    return lab


def _bounding_boxes(lab: np.ndarray, n: int) -> np.ndarray:
    """[n, 4] (y0, y1, x0, x1) half-open boxes of every label (empty labels: zeros)."""
    from scipy.ndimage import find_objects

    boxes = np.zeros((n, 4), dtype=np.int64)
    for i, sl in enumerate(find_objects(lab + 1, max_label=n)):
        if sl is not None:
            boxes[i] = (sl[0].start, sl[0].stop, sl[1].start, sl[1].stop)
    return boxes


def _drop_small_components(lab: np.ndarray, min_area: int) -> np.ndarray:
    """Unlabel 4-connected components (of one label each) smaller than ``min_area`` pixels."""
    if min_area <= 1:
        return lab
    from skimage.measure import label as cc_label

    comp = cc_label(lab + 1, background=0, connectivity=1)
    sizes = np.bincount(comp.ravel())
    small = sizes < min_area
    small[0] = False
    out = lab.copy()
    out[small[comp]] = -1
    return out
