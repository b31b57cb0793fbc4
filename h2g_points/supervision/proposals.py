"""Mask proposals per image, from one of four sources (``supervision.proposals``).

- ``builtin`` (default, no weights): a Felzenszwalb over-segmentation at a working size, merged
  greedily into a region hierarchy (selective-search style) by one or more criteria; the hierarchy
  cut at several region counts gives nested multi-scale masks, and the criteria disagree, so masks of
  different criteria overlap as SAM's do. It sees colour, texture and edges only: objects made of
  differently coloured parts or sharing a colour with their surroundings are split or merged wrongly
  where SAM would not be.
- ``sam``: SAM's automatic mask generation (point grid, batched prompts, predicted-IoU and stability
  filtering, box NMS, small-region clean-up) with a transformers ``SamModel`` from a local folder.
- ``folder``: precomputed masks per image (SAM's JSON records with RLE or boolean segmentations,
  an ``.npz`` with ``masks`` [M,H,W], or a folder of PNG masks).
- ``oracle``: the damaged ground-truth proposals of a synthetic scene (``SCENE/gt/oracle_proposals``).

Every source returns a :class:`~h2g_points.supervision.leaves.ProposalSet` at the image's size.
"""

from __future__ import annotations

import heapq
import json
import os
from pathlib import Path

import cv2
import numpy as np

from h2g_points.errors import InputError
from h2g_points.supervision.leaves import ProposalSet
from h2g_points.utils.rle import rle_decode, rle_encode  # noqa: F401 (rle_encode: part of the folder format API)

# ----------------------------------------------------------------------------------------------
# builtin: over-segmentation + hierarchical merging

_COLOUR_BINS = 8
_TEXTURE_BINS = 8
_SIZE_WEIGHT = 1.0
"""Weight of the selective-search size term (small regions merge first)."""
_STRATEGY_WEIGHTS = {
    # (boundary, colour, texture)
    "boundary": (1.0, 0.5, 0.25),
    "appearance": (0.35, 1.0, 1.0),
}


def _superpixel_features(small: np.ndarray, sp: np.ndarray, S: int, edges: dict | None = None) -> dict:
    """Per-superpixel histograms, sizes and boundary statistics of a small RGB image.

    ``edges`` (optional, maps at the size of ``sp``): ``jump`` (1 where a depth jump is), ``depth``
    and ``crease`` (boundary costs in [0, 1]); their sums over each boundary are kept beside the
    colour edge's."""
    h, w = sp.shape
    lab = cv2.cvtColor(small.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    flat = sp.ravel()
    size = np.bincount(flat, minlength=S).astype(np.float64)
    # colour histograms (L in [0, 100], a, b clipped to [-60, 60]), one block per channel
    lo = np.array([0.0, -60.0, -60.0], np.float32)
    hi = np.array([100.0, 60.0, 60.0], np.float32)
    bins = np.clip(((lab - lo) / (hi - lo) * _COLOUR_BINS).astype(np.int64), 0, _COLOUR_BINS - 1)
    hc = np.zeros((S, 3 * _COLOUR_BINS))
    for c in range(3):
        hc[:, c * _COLOUR_BINS : (c + 1) * _COLOUR_BINS] = np.bincount(
            flat * _COLOUR_BINS + bins[..., c].ravel(), minlength=S * _COLOUR_BINS
        ).reshape(S, _COLOUR_BINS)
    # texture: gradient-orientation histograms of the lightness, weighted by magnitude
    L = cv2.GaussianBlur(lab[..., 0], (0, 0), 1.0)
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy).ravel().astype(np.float64)
    ang = (np.arctan2(gy, gx) % np.pi).ravel()
    tb = np.minimum((ang / np.pi * _TEXTURE_BINS).astype(np.int64), _TEXTURE_BINS - 1)
    ht = np.bincount(flat * _TEXTURE_BINS + tb, weights=mag, minlength=S * _TEXTURE_BINS).reshape(S, -1)
    ht += 1e-3 * size[:, None] / _TEXTURE_BINS  # flat regions: a uniform histogram, not zeros
    # boundaries between 4-neighbouring superpixels: Lab distance across them (smoothed image)
    blur = cv2.GaussianBlur(lab, (0, 0), 1.0)
    a_parts, b_parts, d_parts = [], [], []
    g_parts: dict[str, list[np.ndarray]] = {k: [] for k in (edges or {})}
    for ya, xa, yb, xb in ((slice(None), slice(0, -1), slice(None), slice(1, None)),
                           (slice(0, -1), slice(None), slice(1, None), slice(None))):  # fmt: skip
        sa, sb = sp[ya, xa], sp[yb, xb]
        diff = sa != sb
        a_parts.append(sa[diff])
        b_parts.append(sb[diff])
        d_parts.append(np.linalg.norm(blur[ya, xa][diff] - blur[yb, xb][diff], axis=1))
        for k, m in (edges or {}).items():  # the larger of the two pixels' values
            g_parts[k].append(np.maximum(m[ya, xa][diff], m[yb, xb][diff]))
    a = np.concatenate(a_parts).astype(np.int64)
    b = np.concatenate(b_parts).astype(np.int64)
    d = np.concatenate(d_parts).astype(np.float64)
    lo_, hi_ = np.minimum(a, b), np.maximum(a, b)
    key = lo_ * S + hi_
    uk, inv = np.unique(key, return_inverse=True)
    bsum = np.bincount(inv, weights=d)
    bcnt = np.bincount(inv).astype(np.float64)
    out = {
        "size": size,
        "hc": hc,
        "ht": ht,
        "pairs": np.stack([uk // S, uk % S], axis=1),
        "bsum": bsum,
        "bcnt": bcnt,
        "total": float(h * w),
    }
    for k, parts in g_parts.items():
        out[f"g_{k}"] = np.bincount(inv, weights=np.concatenate(parts).astype(np.float64), minlength=uk.size)
    return out


def _merge_hierarchy(
    feat: dict, S: int, levels: list[int], strategy: str, geo: dict | None = None
) -> list[np.ndarray]:
    """Greedy merging of adjacent regions; the partition (root id per superpixel) at each level.

    ``geo`` (geometry cues, from :func:`_edge_maps`): weights ``depth`` and ``crease`` of the depth
    and crease costs of a boundary, added to its colour edge cost; ``agree``: two regions whose
    boundary is mostly a depth jump are merged only when their colour histograms intersect by more
    than this (otherwise never).
    """
    wb, wc, wt = _STRATEGY_WEIGHTS[strategy]
    size = feat["size"].copy()
    hc = feat["hc"].copy()
    ht = feat["ht"].copy()
    total = feat["total"]
    gkeys = [k for k in ("jump", "depth", "crease") if geo is not None and f"g_{k}" in feat]
    cols = [feat["bsum"], feat["bcnt"]] + [feat[f"g_{k}"] for k in gkeys]
    nbr: list[dict[int, list[float]]] = [dict() for _ in range(S)]
    for (i, j), row in zip(feat["pairs"].tolist(), np.stack(cols, axis=1).tolist()):
        nbr[i][j] = row
        nbr[j][i] = row
    bmean = feat["bsum"] / np.maximum(feat["bcnt"], 1)
    bscale = float(np.median(bmean)) if bmean.size else 1.0
    bscale = max(bscale, 1e-6)
    gw = [0.0 if k == "jump" else float(geo.get(k, 0.0)) for k in gkeys] if geo else []
    agree = float(geo.get("agree", 1.0)) if geo else 1.0
    jump_col = 2 + gkeys.index("jump") if "jump" in gkeys else -1

    # normalised histograms, one row per region (updated on merges); the histogram intersections of
    # one region with many others are one numpy call (row sums are the per-pair sums, bit for bit)
    hcn = hc / size[:, None]
    htn = ht / ht.sum(axis=1, keepdims=True)

    def dists(i: int, ks: list[int]) -> list[float]:
        """The merge costs of region i with each of the regions ks (inf: never merged)."""
        if not ks:
            return []
        inter_cs = np.minimum(hcn[i], hcn[ks]).sum(axis=1) / 3.0
        inter_ts = np.minimum(htn[i], htn[ks]).sum(axis=1)
        out = []
        for j, inter_c, inter_t in zip(ks, inter_cs, inter_ts):
            row = nbr[i][j]
            s, c = row[0], row[1]
            if jump_col >= 0 and row[jump_col] > 0.5 * c and inter_c <= agree:
                out.append(np.inf)  # a depth jump between regions that do not look alike: never merged
                continue
            edge = min(s / c / bscale, 4.0) / 4.0
            for k, wk in enumerate(gw):
                edge += wk * row[2 + k] / c
            out.append(
                wb * edge * 2.0
                + wc * (1.0 - inter_c)
                + wt * (1.0 - inter_t)
                + _SIZE_WEIGHT * (size[i] + size[j]) / total
            )
        return out

    version = [0] * S
    heap = []
    for i in range(S):
        ks = [j for j in nbr[i] if i < j]
        heap.extend((d, i, j, 0, 0) for d, j in zip(dists(i, ks), ks) if d < np.inf)
    heapq.heapify(heap)
    uf = np.arange(S)
    active = S
    out: list[np.ndarray] = []
    targets = sorted({min(k, S) for k in levels}, reverse=True)

    def find_all() -> np.ndarray:
        r = uf.copy()
        while True:
            nxt = r[r]
            if np.array_equal(nxt, r):
                return r
            r = nxt

    ti = 0
    while ti < len(targets) and targets[ti] >= active:
        out.append(find_all())
        ti += 1
    while heap and ti < len(targets):
        _, i, j, vi, vj = heapq.heappop(heap)
        if uf[i] != i or uf[j] != j or version[i] != vi or version[j] != vj:
            continue
        # merge j into i
        uf[j] = i
        size[i] += size[j]
        hc[i] += hc[j]
        ht[i] += ht[j]
        version[i] += 1
        del nbr[i][j]
        del nbr[j][i]
        for k, row in nbr[j].items():
            del nbr[k][j]
            if k in nbr[i]:
                acc = nbr[i][k]
                for q, v in enumerate(row):
                    acc[q] += v
            else:
                nbr[i][k] = list(row)
            nbr[k][i] = nbr[i][k]
        nbr[j] = {}
        hcn[i] = hc[i] / size[i]
        htn[i] = ht[i] / ht[i].sum()
        ks = list(nbr[i])
        for k, dab in zip(ks, dists(i, ks)):  # the cost is symmetric in the two regions
            a, b = (i, k) if i < k else (k, i)
            if dab < np.inf:
                heapq.heappush(heap, (dab, a, b, version[a], version[b]))
        active -= 1
        while ti < len(targets) and targets[ti] >= active:
            out.append(find_all())
            ti += 1
    if ti < len(targets):  # no merge left (blocked by depth jumps): the final partition stands for the rest
        out.append(find_all())
    return out


def _edge_maps(geometry, cfg) -> dict:
    """Per-pixel geometric boundary cues at the working size: ``jump`` (1 at a depth jump, relative to
    the depth), ``depth`` (jump strength in [0, 1]) and ``crease`` (normal crease in [0, 1])."""
    from h2g_points.supervision.geometry import depth_jumps, normal_creases

    g = depth_jumps(geometry)
    c = normal_creases(geometry)
    crease_ref = 1.0 - np.cos(np.deg2rad(cfg.geometry_crease_deg))
    return {
        "jump": (g >= cfg.geometry_jump).astype(np.float32),
        "depth": np.minimum(g / cfg.geometry_jump, 1.0).astype(np.float32),
        "crease": np.minimum(c / max(crease_ref, 1e-6), 1.0).astype(np.float32),
    }


def split_at_jumps(
    sp: np.ndarray, logd: np.ndarray, valid: np.ndarray, jump: float, min_size: int
) -> np.ndarray:
    """Superpixels cut where neighbouring pixels differ by more than ``jump`` in log depth (or one has
    no surface): the 4-connected pieces of each superpixel, numbered 0.. (int64 [h, w]). Pieces
    smaller than ``min_size`` pixels stay with the largest piece of their superpixel (noise in the
    depth does not shatter a superpixel)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    h, w = sp.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols = [], []
    for a, b in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                 ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))):  # fmt: skip
        same = sp[a] == sp[b]
        both = valid[a] & valid[b]
        close = np.abs(logd[a] - logd[b]) < jump
        link = same & ((both & close) | (~valid[a] & ~valid[b]))
        rows.append(idx[a][link])
        cols.append(idx[b][link])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    g = coo_matrix((np.ones(r.size, np.int8), (r, c)), shape=(h * w, h * w))
    _, comp = connected_components(g, directed=False)
    size = np.bincount(comp)
    flat_sp = sp.ravel()
    # the largest piece of every superpixel
    order = np.lexsort((-size[comp], flat_sp))
    first = np.ones(order.size, bool)
    first[1:] = flat_sp[order][1:] != flat_sp[order][:-1]
    largest = np.zeros(int(flat_sp.max()) + 1, np.int64)
    largest[flat_sp[order][first]] = comp[order][first]
    comp = np.where(size[comp] >= min_size, comp, largest[flat_sp])
    _, comp = np.unique(comp, return_inverse=True)
    return comp.reshape(h, w).astype(np.int64)


def builtin_proposals(image: np.ndarray, cfg, geometry=None) -> ProposalSet:
    """Nested, overlapping multi-scale masks from the image alone (see the module docstring).

    ``image`` uint8 [H, W, 3] RGB; ``cfg`` a SupervisionConfig (``builtin_*`` keys). ``geometry``: a
    :class:`~h2g_points.supervision.geometry.ViewGeometry` of the view (any size; resampled to the
    working size) whose depth jumps and normal creases join the colour edges
    (``supervision.geometry_edges``).
    """
    from skimage.segmentation import felzenszwalb

    H, W = image.shape[:2]
    s = min(1.0, cfg.builtin_work_side / max(H, W))
    small = (
        image
        if s >= 1.0
        else cv2.resize(image, (max(1, round(W * s)), max(1, round(H * s))), interpolation=cv2.INTER_AREA)
    )
    h, w = small.shape[:2]
    sp = felzenszwalb(small, scale=cfg.builtin_segment_scale, sigma=0.8, min_size=max(8, int(h * w * 2e-4)))
    sp = sp.astype(np.int64)
    edges, geo = None, None
    if geometry is not None and getattr(cfg, "geometry_edges", False):
        gm = geometry.resized((h, w))
        logd = np.where(gm.valid, np.log(np.maximum(gm.depth, 1e-12)), 0.0).astype(np.float32)
        sp = split_at_jumps(sp, logd, gm.valid, cfg.geometry_jump, max(8, int(h * w * 2e-4)))
        edges = _edge_maps(gm, cfg)
        geo = {
            "depth": cfg.geometry_depth_weight,
            "crease": cfg.geometry_crease_weight,
            "agree": cfg.geometry_jump_agree,
        }
    S = int(sp.max()) + 1
    feat = _superpixel_features(small, sp, S, edges)
    rows: dict[bytes, np.ndarray] = {}
    sizes = feat["size"]
    total = feat["total"]
    for strategy in cfg.builtin_strategies:
        for part in _merge_hierarchy(feat, S, list(cfg.builtin_levels), strategy, geo):
            for r in np.unique(part):
                member = part == r
                frac = sizes[member].sum() / total
                if not cfg.builtin_min_area <= frac <= cfg.builtin_max_area:
                    continue
                rows.setdefault(np.packbits(member).tobytes(), member)
    members = np.array(list(rows.values()), dtype=bool).reshape(-1, S)
    cells = (
        sp.astype(np.int32)
        if s >= 1.0
        else cv2.resize(sp.astype(np.int32), (W, H), interpolation=cv2.INTER_NEAREST)
    )
    return ProposalSet(cells, members)


# ----------------------------------------------------------------------------------------------
# folder / oracle: precomputed masks


FOLDER_SUFFIXES = (".json", ".npz")


def folder_entry(folder: Path, stem: str) -> Path | None:
    """The file (or PNG folder) holding the masks of image ``stem`` in ``folder``."""
    for cand in (folder / f"{stem}.json", folder / f"{stem}.npz", folder / stem):
        if cand.is_file() or (cand.is_dir() and any(cand.glob("*.png"))):
            return cand
    return None


def check_folder_names(folder: Path, stems: list[str], what: str) -> None:
    """Every image has an entry in ``folder``, and every entry names an image of the scene."""
    if not folder.is_dir():
        raise InputError(f"{what} {folder}: expected a folder of precomputed masks, found none")
    known = set(stems)
    unknown = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_dir():
            name = p.name
        elif p.suffix in FOLDER_SUFFIXES:
            name = p.stem
        else:
            continue
        if name not in known:
            unknown.append(p.name)
    if unknown:
        shown = ", ".join(unknown[:3]) + (" ..." if len(unknown) > 3 else "")
        raise InputError(
            f"{what} {folder}: {len(unknown)} entries name no image of the scene ({shown}); "
            f"expected <stem>.json, <stem>.npz or <stem>/ with stems such as {sorted(known)[0]!r}"
        )
    missing = [s for s in stems if folder_entry(folder, s) is None]
    if missing:
        shown = ", ".join(missing[:3]) + (" ..." if len(missing) > 3 else "")
        raise InputError(
            f"{what} {folder}: no masks for {len(missing)} of {len(stems)} images ({shown}); "
            "expected <stem>.json, <stem>.npz or a folder <stem>/ of PNG masks"
        )


def read_folder_masks(folder: str | os.PathLike, stem: str, shape: tuple[int, int]) -> np.ndarray:
    """bool [M, H, W] masks of image ``stem`` from ``folder`` (formats: see the module docstring).

    ``shape`` (H, W) is the image's size; larger masks with its aspect ratio (made at the photo's size
    for a resized view) are resized to it (nearest), other sizes are an error naming the file.
    """
    folder = Path(folder)
    path = folder_entry(folder, stem)
    if path is None:
        raise InputError(
            f"{folder}: no masks for image {stem!r} (expected {stem}.json, {stem}.npz or a folder {stem}/ of PNG masks)"
        )
    H, W = shape
    if path.suffix == ".npz" and path.is_file():
        try:
            with np.load(path) as data:
                if "masks" not in data:
                    raise InputError(
                        f"{path}: expected an array 'masks' [M,H,W], found keys {sorted(data.files)}"
                    )
                masks = np.asarray(data["masks"])
        except (OSError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"{path}: not a readable .npz file ({exc})") from None
        if masks.ndim == 2:
            masks = masks[None]
        if masks.ndim != 3:
            raise InputError(f"{path}: expected 'masks' [M,{H},{W}], got shape {masks.shape}")
        masks = masks.astype(bool)
    elif path.suffix == ".json" and path.is_file():
        masks = _read_sam_json(path, H, W)
    else:
        files = sorted(path.glob("*.png"), key=lambda p: (len(p.stem), p.stem))
        out = []
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(f"{f}: not a readable PNG mask")
            if img.ndim == 3:
                img = img.max(axis=2)
            out.append(img > 0)
        shapes = {m.shape for m in out}
        if len(shapes) > 1:
            raise InputError(f"{path}: PNG masks of different sizes {sorted(shapes)}; expected {W}x{H} each")
        masks = np.stack(out) if out else np.zeros((0, H, W), bool)
    mh, mw = masks.shape[1:]
    if mh > H and mw > W and abs(mh * W / mw - H) <= 1.0:
        # larger, with the same aspect ratio: masks made at the photos' size for views made smaller by
        # scene.max_side or the working resolution (scene.work_side), resized like labels (nearest)
        small = [cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0 for m in masks]
        masks = np.stack(small) if small else np.zeros((0, H, W), bool)
    if masks.shape[1:] != (H, W):
        raise InputError(
            f"{path}: masks are {masks.shape[2]}x{masks.shape[1]} (WxH), expected the image's {W}x{H}"
        )
    return masks


def _read_sam_json(path: Path, H: int, W: int) -> np.ndarray:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("annotations", data.get("masks"))
    if not isinstance(data, list):
        raise InputError(
            f"{path}: expected a list of records with 'segmentation' (SAM's output), got {type(data).__name__}"
        )
    out = []
    for i, rec in enumerate(data):
        seg = rec.get("segmentation") if isinstance(rec, dict) else None
        if seg is None:
            raise InputError(f"{path}: record {i} has no 'segmentation'")
        try:
            if isinstance(seg, dict):
                m = rle_decode(seg)
            else:
                m = np.asarray(seg, dtype=bool)
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(
                f"{path}: record {i}: 'segmentation' is neither COCO RLE nor a boolean array ({exc})"
            ) from None
        if m.shape != (H, W):
            raise InputError(
                f"{path}: record {i} is {m.shape[1]}x{m.shape[0]} (WxH), expected the image's {W}x{H}"
            )
        out.append(m)
    return np.stack(out) if out else np.zeros((0, H, W), bool)


def oracle_folder(scene_dir: str | os.PathLike) -> Path:
    return Path(scene_dir) / "gt" / "oracle_proposals"


# ----------------------------------------------------------------------------------------------
# sam: automatic mask generation with a transformers SamModel

_MODELS: dict = {}


def torch_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _read_preprocessor(folder: Path) -> dict:
    """image_mean / image_std / size of the processor saved with a checkpoint (either file name)."""
    for name in ("preprocessor_config.json", "processor_config.json"):
        f = folder / name
        if f.exists():
            data = json.loads(f.read_text())
            return data.get("image_processor", data)
    return {}


def load_sam(checkpoint: str, device: str = "cpu"):
    """(model, preprocessor settings) of a local SamModel folder, cached per process."""
    key = ("sam", checkpoint, device)
    if key in _MODELS:
        return _MODELS[key]
    folder = Path(checkpoint)
    if not checkpoint or not (folder / "config.json").exists():
        raise InputError(
            f"supervision.sam_checkpoint: expected a local SamModel folder with config.json "
            f"(e.g. a download of facebook/sam-vit-huge), got {checkpoint!r}"
        )
    from h2g_points.errors import require

    transformers = require("transformers", "models", "SAM proposals")
    model = transformers.SamModel.from_pretrained(str(folder)).to(torch_device(device)).eval()
    pre = _read_preprocessor(folder)
    _MODELS[key] = (model, pre)
    return _MODELS[key]


def _point_grid(n: int) -> np.ndarray:
    """[n*n, 2] (x, y) in [0, 1], as SAM's build_point_grid."""
    offset = 1.0 / (2 * n)
    side = np.linspace(offset, 1 - offset, n)
    xs, ys = np.meshgrid(side, side)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def _box_nms(boxes, scores, thresh: float):
    """Indices kept by greedy NMS on xyxy boxes (highest score first), as torchvision's nms."""
    import torch

    order = torch.argsort(scores, descending=True, stable=True)
    boxes = boxes.float()
    area = (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)
    keep = []
    suppressed = torch.zeros(boxes.shape[0], dtype=torch.bool)
    for idx in order.tolist():
        if suppressed[idx]:
            continue
        keep.append(idx)
        xy0 = torch.maximum(boxes[idx, :2], boxes[:, :2])
        xy1 = torch.minimum(boxes[idx, 2:], boxes[:, 2:])
        inter = (xy1 - xy0).clamp(min=0).prod(dim=1)
        iou = inter / (area[idx] + area - inter).clamp(min=1e-9)
        suppressed |= iou > thresh
    return torch.as_tensor(keep, dtype=torch.long)


def _mask_boxes(masks):
    """xyxy boxes [M, 4] of bool masks [M, H, W] (SAM's batched_mask_to_box; empty: zeros)."""
    import torch

    M, H, W = masks.shape
    if M == 0:
        return torch.zeros((0, 4))
    rows = masks.any(dim=2)
    cols = masks.any(dim=1)
    ar_h = torch.arange(H)[None]
    ar_w = torch.arange(W)[None]
    y0 = torch.where(rows, ar_h, H).min(dim=1).values
    y1 = torch.where(rows, ar_h, -1).max(dim=1).values
    x0 = torch.where(cols, ar_w, W).min(dim=1).values
    x1 = torch.where(cols, ar_w, -1).max(dim=1).values
    boxes = torch.stack([x0, y0, x1, y1], dim=1).float()
    empty = ~rows.any(dim=1)
    boxes[empty] = 0
    return boxes


def _remove_small_regions(mask: np.ndarray, area: int, mode: str) -> tuple[np.ndarray, bool]:
    """SAM's remove_small_regions: drop islands ('islands') or fill holes ('holes') under ``area``."""
    correct_holes = mode == "holes"
    working = (correct_holes ^ mask).astype(np.uint8)
    n, regions, stats, _ = cv2.connectedComponentsWithStats(working, 8)
    sizes = stats[:, -1][1:]
    small = [i + 1 for i, s in enumerate(sizes) if s < area]
    if not small:
        return mask, False
    fill = [0] + small
    if not correct_holes:
        fill = [i for i in range(n) if i not in fill]
        if not fill:  # keep the largest region if every one is small
            fill = [int(np.argmax(sizes)) + 1]
    return np.isin(regions, fill), True


def sam_proposals(image: np.ndarray, cfg) -> ProposalSet:
    """SAM automatic mask generation on one image (single crop, as SAM's default generator).

    Follows segment_anything's SamAutomaticMaskGenerator: a regular grid of
    ``sam_points_per_side``^2 foreground points, prompted ``sam_points_per_batch`` at a time with
    three masks each; masks are kept when their predicted IoU >= ``sam_pred_iou_thresh`` and their
    stability score (IoU of the mask thresholded at +/- ``sam_stability_score_offset``) >=
    ``sam_stability_score_thresh``; box NMS at ``sam_box_nms_thresh``; then holes and islands
    smaller than ``sam_min_mask_region_area`` are removed and NMS runs again preferring unchanged masks.
    """
    import torch
    import torch.nn.functional as F

    model, pre = load_sam(cfg.sam_checkpoint, cfg.model_device)
    dev = next(model.parameters()).device
    H, W = image.shape[:2]
    target = int(model.config.vision_config.image_size)
    mean = np.asarray(pre.get("image_mean", [0.485, 0.456, 0.406]), np.float32)
    std = np.asarray(pre.get("image_std", [0.229, 0.224, 0.225]), np.float32)
    scale = target / max(H, W)
    nh, nw = int(H * scale + 0.5), int(W * scale + 0.5)
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
    x = np.zeros((target, target, 3), np.float32)
    x[:nh, :nw] = (resized - mean) / std
    pixel_values = torch.from_numpy(x).permute(2, 0, 1)[None].to(dev)

    points = _point_grid(cfg.sam_points_per_side) * np.array([W, H], np.float64)  # image pixels
    masks_kept, iou_kept = [], []
    with torch.inference_mode():
        emb = model.get_image_embeddings(pixel_values)
        for b in range(0, points.shape[0], cfg.sam_points_per_batch):
            pts = torch.as_tensor(
                points[b : b + cfg.sam_points_per_batch] * scale, dtype=torch.float32, device=dev
            )
            out = model(
                image_embeddings=emb,
                input_points=pts[None, :, None, :],
                input_labels=torch.ones((1, pts.shape[0], 1), dtype=torch.long, device=dev),
                multimask_output=True,
            )
            low = out.pred_masks[0].flatten(0, 1)  # [P*3, h, w]
            iou = out.iou_scores[0].flatten()
            sel = iou >= cfg.sam_pred_iou_thresh
            if not sel.any():
                continue
            low, iou = low[sel], iou[sel]
            up = F.interpolate(low[:, None].float(), (target, target), mode="bilinear", align_corners=False)
            up = up[..., :nh, :nw]
            logits = F.interpolate(up, (H, W), mode="bilinear", align_corners=False)[:, 0]
            off = cfg.sam_stability_score_offset
            inter = (logits > off).flatten(1).sum(1).float()
            union = (logits > -off).flatten(1).sum(1).float()
            stab = torch.where(union > 0, inter / union.clamp(min=1), torch.zeros_like(union))
            keep = stab >= cfg.sam_stability_score_thresh
            if keep.any():
                masks_kept.append((logits[keep] > 0).cpu())
                iou_kept.append(iou[keep].float().cpu())
    if not masks_kept:
        return ProposalSet.from_masks(np.zeros((0, H, W), bool))
    masks = torch.cat(masks_kept)
    scores = torch.cat(iou_kept)
    nonempty = masks.flatten(1).any(1)
    masks, scores = masks[nonempty], scores[nonempty]
    keep = _box_nms(_mask_boxes(masks), scores, cfg.sam_box_nms_thresh)
    masks = masks[keep].numpy()
    if cfg.sam_min_mask_region_area > 0 and masks.shape[0]:
        cleaned, unchanged = [], []
        for m in masks:
            m2, ch1 = _remove_small_regions(m, cfg.sam_min_mask_region_area, "holes")
            m2, ch2 = _remove_small_regions(m2, cfg.sam_min_mask_region_area, "islands")
            cleaned.append(m2)
            unchanged.append(float(not (ch1 or ch2)))
        t = torch.from_numpy(np.stack(cleaned))
        keep = _box_nms(_mask_boxes(t), torch.tensor(unchanged), cfg.sam_box_nms_thresh)
        masks = np.stack(cleaned)[keep.numpy()]
    masks = masks[masks.reshape(masks.shape[0], -1).any(1)]
    return ProposalSet.from_masks(masks)


# ----------------------------------------------------------------------------------------------


def image_proposals(
    image: np.ndarray, cfg, *, stem: str, scene_dir: str | os.PathLike | None = None, geometry=None
) -> ProposalSet:
    """Proposals of one image (uint8 [H, W, 3] RGB) from the configured source (``geometry``: the
    view's rendered geometry, used by the 'builtin' source)."""
    H, W = image.shape[:2]
    if cfg.proposals == "builtin":
        return builtin_proposals(image, cfg, geometry)
    if cfg.proposals == "sam":
        return sam_proposals(image, cfg)
    if cfg.proposals == "folder":
        if not cfg.proposals_path:
            raise InputError(
                "config key 'supervision.proposals_path': expected a folder of masks for proposals='folder', got ''"
            )
        return ProposalSet.from_masks(read_folder_masks(cfg.proposals_path, stem, (H, W)))
    if cfg.proposals == "oracle":
        if scene_dir is None:
            raise InputError("supervision.proposals='oracle' needs the scene folder (gt/oracle_proposals)")
        return ProposalSet.from_masks(read_folder_masks(oracle_folder(scene_dir), stem, (H, W)))
    raise InputError(f"config key 'supervision.proposals': unknown source {cfg.proposals!r}")
