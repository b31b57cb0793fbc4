"""3D proposals from the colour stage's fitted splats, consistent across views by construction.

The splat cloud is segmented once per scene (:func:`segment_splats`) into *partitions* (each a
label per splat); every partition is rendered into each view as the masks of its segments' visible,
unoccluded parts (:func:`~h2g_points.supervision.geometry.visible_segments`) and the masks join
the view's proposals (:func:`segment_masks`). scipy only (KD-trees, sparse graphs, Delaunay).

1. **Cloud and unit.** Splats with opacity >= MIN_OPACITY and a footprint under HUGE_FOOTPRINT
   spacings. The unit of distance is the cloud's spacing ``s``: the lower quartile of the splats'
   distances to their 4th nearest neighbour (the spacing where the cloud is dense; COLMAP scenes
   have no metric scale). Every splat has its own spacing (that distance, at least ``s``) and a
   local plane (least squares over its 12 nearest splats).
2. **Support planes** (RANSAC): hypotheses are the local planes of random splats; a plane's inliers
   lie within ``geometry_plane_tol`` of their own spacings of it and have local normals within ~30
   degrees of its normal; the best hypotheses are refined by least squares on their inliers. Every
   connected piece of the winner's inliers with at least ``geometry_plane_min_frac`` of the cloud
   is a surface of its own; the search repeats on the rest (``geometry_max_planes``). A surface
   *bounds the scene* (a floor, a wall) when the cameras are on one side of it and nearly all splats
   too (BOUNDING_FRAC), not counting those hidden behind its piece: partition ``room``. Up is the
   first of the cameras' image up, left, right and down that a bounding surface faces as a floor
   (``geometry_up: floor``; photos stored a quarter turn off), else minus the cameras' mean
   image-down axis. A room's walls (bounding surfaces that face neither up nor down, when there is
   a floor) are one segment of ``room`` (``geometry_walls: joined``; each wall a segment of
   ``room_planes``), and a sparse splat inside a bounding surface's footprint, within
   ``geometry_room_shell`` of its own spacings in front of it or anywhere behind it, joins it.
3. **Support surfaces inside.** Up-facing planes that
   do not bound the scene, and those found inside each cluster of what is off the room (at least
   ``geometry_inner_min_frac`` of the cluster: a table top, a chair's seat, the top of a brick),
   are the inner support surfaces: partition ``support``; two in one plane, ``geometry_merge_pieces``
   of the smaller inside the larger's footprint, are one. They are proposals of their own, never
   the parent of what stands on them (a surface's mask does not hold the objects standing on it).
4. **Clusters.** Splats off every surface and densely sampled (own spacing at most
   ``geometry_dense`` times ``s``: a textureless surface is a sparse scatter of splats in depth that
   would link everything) are linked when closer than a factor of ``geometry_radii`` times the
   smaller of their two spacings (single linkage; a link is judged by the denser side, and the
   components of a smaller factor nest inside those of a larger one).
5. **Support tree** (:func:`support_tree`). A cluster *hangs below* a surface when it touches it, lies
   below it and inside its footprint (a table's legs), or, with ``geometry_through``, reaches both
   above and below it there (a chair's back running on into its rear legs): the surface and what
   hangs below it are an object (partition ``supported``; what hangs alone: ``hanging``). A cluster
   *stands on* a surface
   when it touches it from above inside the footprint, or links to a cluster standing on it and lies
   above it and inside its footprint; a surface whose object stands on another surface is that
   one's child, unless its object reaches the floor (``geometry_grounded_roots``: a table over a
   chair tucked under it stands on the floor, not on the chair's seat) or less than
   ``geometry_child_within`` of the surface lies inside the other's footprint. A root surface's
   group -- its object, what stands on it and its children's groups (a table with everything on
   it) -- is a segment of the top level (partition ``top``); the other
   clusters at the largest factor are the rest of it; deeper groups are ``support_group_<depth>``.
6. **Scene groups.** Top-level segments that touch no bounding surface and link to each other are
   joined (partition ``scene``: two bricks with tools across them, on a white table the splats do
   not hold); segments standing on the floor stay apart (a chair beside a table). The sparse splats
   of those free segments join them as border points (``geometry_border_reach``).
7. **Objects**: the clusters inside each top-level segment at every factor (``object_f<factor>``).

The top-level map of a view (:func:`top_level_map`: ``room`` then ``scene``/``top``) is what
:func:`straddling` tests the image's own proposals against. ``WORK/supervision/geometry/segments3d.npz``
caches the segmentation per scene.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MIN_OPACITY = 0.1
"""Splats more transparent than this take no part in the 3D segmentation."""
HUGE_FOOTPRINT = 50.0
"""Splats whose largest scale exceeds this many spacings take no part (background blobs)."""
BOUNDING_FRAC = 0.03
"""A plane bounds the scene when at most this fraction of the other splats lies on its far side."""
MIN_CLUSTER = 20
"""Clusters with fewer splats are noise (label -1)."""
LINK_NEIGHBOURS = 32
"""Link candidates per splat in the clustering (its nearest neighbours)."""
STAND_FRAC = 0.8
"""A cluster stands on (hangs below) a support surface when this fraction of its splats off the
plane lies above (below) it."""
HANG_FRAC = 0.8
"""... and hangs below it when this fraction of it lies inside the surface's footprint."""
THROUGH_FRAC = 0.1
"""A cluster passes through a support surface when this fraction of its splats off the plane lies on
either side of it (``geometry_through``)."""
FOOTPRINT_MARGIN = 3.0
"""A surface's footprint: the convex hull of its splats in its plane, grown by this many spacings."""
TOUCH_POINTS = 3
"""A cluster with this many splats within twice its reach of a surface touches it."""
RANSAC_ITERS = 1024
"""Plane hypotheses per search: least-squares planes of random splats' neighbourhoods."""
RANSAC_REFINE = 8
"""The best hypotheses are refined on their inliers; the best refined plane wins."""
LOCAL_NEIGHBOURS = 12
"""Neighbours of a splat's local plane (its normal, the plane hypotheses)."""
NORMAL_COS = 0.85
"""A plane's inliers have local normals within about 30 degrees of its normal."""
RANSAC_SAMPLE = 8000
"""Hypotheses are scored on at most this many splats."""
UP_COS = 0.8
"""An inner support plane faces up when |normal . up| exceeds this (about 37 degrees)."""
LOCAL_TOL_CAP = 8.0
"""A splat's plane tolerance follows its own spacing up to this many times the cloud's."""


@dataclass
class Segmentation3D:
    """Partitions of the splats (see the module docstring)."""

    labels: np.ndarray  # int32 [P, N]
    names: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    @property
    def n_partitions(self) -> int:
        return int(self.labels.shape[0])

    @property
    def n_splats(self) -> int:
        return int(self.labels.shape[1])

    def save(self, path, **extra) -> Path:
        from h2g_points.utils.io import atomic_savez

        return atomic_savez(
            path,
            labels=self.labels.astype(np.int32),
            names=np.array(json.dumps(self.names)),
            info=np.array(json.dumps(self.info, sort_keys=True)),
            **extra,
        )

    @staticmethod
    def load(path) -> Segmentation3D:
        with np.load(path, allow_pickle=False) as z:
            return Segmentation3D(
                labels=z["labels"].astype(np.int32),
                names=list(json.loads(str(z["names"]))),
                info=json.loads(str(z["info"])),
            )


# ----------------------------------------------------------------------------------------------
# small parts


SPACING_QUANTILE = 0.25
"""The cloud's spacing is this quantile of the distances to the 4th nearest neighbour: the spacing
of the densely sampled parts (objects the cameras look at), not of the sparse background."""


def cloud_spacing(
    xyz: np.ndarray, rng: np.random.Generator, k: int = 4, quantile: float = SPACING_QUANTILE
) -> float:
    """``quantile`` of the distances of the points to their ``k``-th nearest neighbour (on a
    subsample of 20000)."""
    from scipy.spatial import cKDTree

    if xyz.shape[0] <= k:
        return 1.0
    tree = cKDTree(xyz)
    sub = xyz if xyz.shape[0] <= 20000 else xyz[rng.choice(xyz.shape[0], 20000, replace=False)]
    d, _ = tree.query(sub, k=k + 1)
    s = float(np.quantile(d[:, k], quantile))
    return s if s > 0 else 1.0


def up_direction(views) -> np.ndarray | None:
    """World 'up' from the cameras: minus their mean image-down axis (None when they disagree)."""
    ups = image_ups(views)
    return ups[0][1] if ups and ups[0][0] == "image up" else None


def image_ups(views) -> list[tuple[str, np.ndarray]]:
    """The candidates for world 'up' from the cameras' image axes, in order: minus their mean
    image-down axis (photos held upright), the mean image-left and image-right axes (photos stored
    a quarter turn off, as a phone held upright may write them), the mean image-down axis; each
    only when the cameras agree on it (the mean unit axis at least 0.5 long)."""
    if not views:
        return []
    rot = np.array([np.asarray(v.cam_from_world, np.float64)[:3, :3] for v in views])
    out = []
    for name, axis, sign in (
        ("image up", 1, -1.0),
        ("image left", 0, -1.0),
        ("image right", 0, 1.0),
        ("image down", 1, 1.0),
    ):
        m = sign * rot[:, axis].mean(axis=0)
        n = float(np.linalg.norm(m))
        if n >= 0.5:
            out.append((name, m / n))
    return out


def choose_up(views, bounding: list[dict], cameras: np.ndarray) -> tuple[np.ndarray | None, str]:
    """World 'up' and where it came from: the first of :func:`image_ups` that a surface bounding the
    scene faces, with the cameras on its facing side (a floor); without such a floor, the cameras'
    image up (or None)."""
    for name, u in image_ups(views):
        if any(_camera_side(p, cameras) * float(p["normal"] @ u) > UP_COS for p in bounding):
            return u, name
    return up_direction(views), "image up"


def radius_components(xyz: np.ndarray, radius: float) -> np.ndarray:
    """int64 [n] connected components of the points linked within ``radius`` (single linkage on voxels
    of side radius / 2: points of one voxel are linked, voxels whose centroids lie within the radius)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = xyz.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    v = np.floor((xyz - xyz.min(axis=0)) / (radius / 2.0)).astype(np.int64)
    dims = v.max(axis=0) + 1
    key = (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
    _, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    V = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=V).astype(np.float64)
    cent = (
        np.stack([np.bincount(inv, weights=xyz[:, c], minlength=V) for c in range(3)], axis=1) / cnt[:, None]
    )
    pairs = cKDTree(cent).query_pairs(radius, output_type="ndarray")
    g = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(V, V))
    _, comp = connected_components(g, directed=False)
    return comp[inv].astype(np.int64)


def linked_components(xyz: np.ndarray, local: np.ndarray, factors: list[float], k: int = LINK_NEIGHBOURS):
    """Connected components (int64 [n] each) of the points linked when their distance is at most
    ``factor * min(local_i, local_j)`` (``local`` [n]: each point's own spacing), one per factor: a
    link is judged by the denser side, so a sparse background does not reach into a dense object,
    and the components of a smaller factor nest in those of a larger one. Candidates are the ``k``
    nearest neighbours (exact when a point's k-th neighbour lies beyond its largest radius)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = xyz.shape[0]
    if n == 0:
        return [np.zeros(0, np.int64) for _ in factors]
    kk = min(k + 1, n)
    d, nb = cKDTree(xyz).query(xyz, k=kk)
    d = np.asarray(d).reshape(n, kk)[:, 1:]
    nb = np.asarray(nb).reshape(n, kk)[:, 1:]
    lim = np.minimum(local[:, None], local[nb])
    rows = np.repeat(np.arange(n), kk - 1)
    out = []
    for f in factors:
        sel = (d <= f * lim).ravel()
        g = coo_matrix((np.ones(int(sel.sum()), np.int8), (rows[sel], nb.ravel()[sel])), shape=(n, n))
        out.append(connected_components(g, directed=False)[1].astype(np.int64))
    return out


def cluster_adjacency(xyz: np.ndarray, local: np.ndarray, labels: np.ndarray, factor: float) -> list[set]:
    """For every cluster of ``labels`` (int [n], -1: none), the clusters it links to at ``factor``
    (the linking rule of :func:`linked_components`)."""
    from scipy.spatial import cKDTree

    n = xyz.shape[0]
    K = int(labels.max()) + 1 if labels.size else 0
    adj: list[set] = [set() for _ in range(K)]
    if n < 2 or K == 0:
        return adj
    kk = min(LINK_NEIGHBOURS + 1, n)
    d, nb = cKDTree(xyz).query(xyz, k=kk)
    d, nb = np.asarray(d).reshape(n, kk)[:, 1:], np.asarray(nb).reshape(n, kk)[:, 1:]
    link = d <= factor * np.minimum(local[:, None], local[nb])
    a = np.repeat(labels, kk - 1)[link.ravel()]
    b = labels[nb.ravel()[link.ravel()]]
    sel = (a >= 0) & (b >= 0) & (a != b)
    for i, j in set(zip(a[sel].tolist(), b[sel].tolist())):
        adj[i].add(j)
        adj[j].add(i)
    return adj


def _relabel(comp: np.ndarray, min_size: int) -> np.ndarray:
    """Components numbered 0.. by decreasing size; those under ``min_size`` become -1."""
    if comp.size == 0:
        return comp.astype(np.int64)
    ids, inv, counts = np.unique(comp, return_inverse=True, return_counts=True)
    order = np.argsort(-counts, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    out = rank[inv.reshape(-1)]
    out[counts[inv.reshape(-1)] < min_size] = -1
    big = np.unique(out[out >= 0])
    remap = np.full(order.size, -1, np.int64)
    remap[big] = np.arange(big.size)
    return np.where(out >= 0, remap[np.maximum(out, 0)], -1)


def local_frames(xyz: np.ndarray, k: int = LOCAL_NEIGHBOURS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: the centroid [n, 3] and unit normal [n, 3] (least-squares plane) of its ``k`` nearest
    neighbours, and its distance to the 4th nearest [n]."""
    from scipy.spatial import cKDTree

    n = xyz.shape[0]
    k = min(k, n)
    d, nb = cKDTree(xyz).query(xyz, k=k)
    d = np.asarray(d).reshape(n, k)
    nb = np.asarray(nb).reshape(n, k)
    centre = np.zeros((n, 3))
    normal = np.zeros((n, 3))
    for lo in range(0, n, 50000):  # batched: [b, k, 3] neighbourhoods
        pts = xyz[nb[lo : lo + 50000]]
        c = pts.mean(axis=1)
        q = pts - c[:, None]
        _, v = np.linalg.eigh(np.einsum("ikc,ikd->icd", q, q))
        centre[lo : lo + 50000] = c
        normal[lo : lo + 50000] = v[:, :, 0]
    return centre, normal, d[:, min(4, k - 1)]


def ransac_plane(
    xyz: np.ndarray,
    tol: np.ndarray,
    normals: np.ndarray,
    centres: np.ndarray,
    rng: np.random.Generator,
    up: np.ndarray | None = None,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """(unit normal, offset, inlier bool [n]) of the plane ``n . x + d = 0`` with the most inliers: points
    within their tolerance ``tol`` [n] of it whose local ``normals`` [n, 3] are within ~30 degrees of its
    normal. Hypotheses: the local planes (``centres``, ``normals``) of random points; the best few are
    refined on their inliers. With ``up``, only planes facing up (|n . up| > UP_COS). None: no plane."""
    n = xyz.shape[0]
    if n < 3:
        return None
    pick = np.arange(n) if n <= RANSAC_SAMPLE else rng.choice(n, RANSAC_SAMPLE, replace=False)
    seeds = rng.integers(0, n, size=RANSAC_ITERS)
    nrm, a = normals[seeds], centres[seeds]
    if up is not None:
        face = np.abs(nrm @ up) > UP_COS
        nrm, a = nrm[face], a[face]
    if nrm.shape[0] == 0:
        return None
    d = -(nrm * a).sum(axis=1)

    def inliers_of(nv, dv):
        return (np.abs(xyz @ nv + dv) < tol) & (np.abs(normals @ nv) > NORMAL_COS)

    near = np.abs(xyz[pick] @ nrm.T + d[None, :]) < tol[pick, None]
    counts = (near & (np.abs(normals[pick] @ nrm.T) > NORMAL_COS)).sum(axis=0)
    best_fit, best_count = None, -1
    for h in np.argsort(-counts, kind="stable")[:RANSAC_REFINE]:
        normal, off = nrm[h], float(d[h])
        for _ in range(2):  # least-squares plane of the inliers, twice
            inl = inliers_of(normal, off)
            if inl.sum() < 3:
                break
            p = xyz[inl]
            c0 = p.mean(axis=0)
            _, _, vt = np.linalg.svd(p - c0, full_matrices=False)
            if up is not None and abs(float(vt[2] @ up)) <= UP_COS:
                break
            normal, off = vt[2], float(-(vt[2] @ c0))
        inl = inliers_of(normal, off)
        if int(inl.sum()) > best_count:
            best_fit, best_count = (normal, off, inl), int(inl.sum())
    return best_fit


def find_planes(
    xyz: np.ndarray,
    idx: np.ndarray,
    *,
    spacing: float,
    tol: np.ndarray,
    normals: np.ndarray,
    centres: np.ndarray,
    min_count: int,
    max_planes: int,
    rng: np.random.Generator,
    up: np.ndarray | None = None,
) -> list[dict]:
    """Support planes among the points ``xyz[idx]`` (``tol`` [N]: inlier distance of every point): a
    list of {normal, offset, members (indices into xyz)}, each the connected pieces of a RANSAC
    plane's inliers with at least ``min_count`` points. A slab without such a piece is not searched
    again; the search stops when the best plane left has fewer inliers than ``min_count``."""
    planes: list[dict] = []
    pool = np.asarray(idx, np.int64)  # where planes are searched: not yet tried
    for _ in range(3 * max_planes):
        if len(planes) >= max_planes or pool.size < max(min_count, 3):
            break
        fit = ransac_plane(xyz[pool], tol[pool], normals[pool], centres[pool], rng, up)
        if fit is None:
            break
        normal, off, inl = fit
        cand = pool[inl]
        if cand.size < min_count:
            break
        # pieces linked at twice the inliers' own spacing (a wall far from the cameras is sparse)
        own = cloud_spacing(xyz[cand], rng, quantile=0.5) if cand.size > 8 else spacing
        comp = _relabel(radius_components(xyz[cand], 2.0 * max(own, spacing)), min_count)
        for piece in range(int(comp.max()) + 1 if comp.size else 0):  # each piece a surface of its own
            planes.append({"normal": normal, "offset": off, "members": cand[comp == piece]})
        tried = np.ones(xyz.shape[0], bool)
        tried[cand] = False
        pool = pool[tried[pool]]
    return planes


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """[3, 2] orthonormal in-plane axes of a unit normal."""
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1)], axis=1)


def _plane_footprint(xyz: np.ndarray, members: np.ndarray, normal: np.ndarray, local: np.ndarray):
    """A surface's footprint as a test ``inside(points [n, 3]) -> bool [n]``: the convex hull of its
    splats ``xyz[members]`` in its plane (axes from ``normal``), grown by FOOTPRINT_MARGIN times their
    median spacing, the points projected onto the plane."""
    c0 = xyz[members].mean(axis=0)
    basis = plane_basis(normal)
    inside = _footprint((xyz[members] - c0) @ basis, FOOTPRINT_MARGIN * float(np.median(local[members])))
    return lambda q: inside((q - c0) @ basis)


def _camera_side(plane: dict, cameras: np.ndarray) -> float:
    """+1 when most of the ``cameras`` [V, 3] lie on the side the plane's normal points to (or there
    are none), else -1: times the normal, the normal facing the cameras."""
    if cameras.shape[0] and float(np.mean(cameras @ plane["normal"] + plane["offset"] > 0)) < 0.5:
        return -1.0
    return 1.0


def bounds_scene(
    plane: dict, xyz: np.ndarray, idx: np.ndarray, tol: np.ndarray, local: np.ndarray, cameras: np.ndarray
) -> bool:
    """The cameras (``cameras`` [V, 3] centres; 90 % of them) are on one side of the plane and nearly
    all of ``xyz[idx]`` (other than the plane's own points) too, not counting what lies behind the
    plane's own piece (inside its footprint: hidden behind it, such as the splats a textureless
    table top scatters below itself)."""
    others = np.setdiff1d(idx, plane["members"], assume_unique=False)
    if others.size == 0:
        return True
    sd = xyz[others] @ plane["normal"] + plane["offset"]
    t = tol[others]
    if cameras.shape[0]:
        side = float(np.mean(cameras @ plane["normal"] + plane["offset"] > 0))
        if 0.1 < side < 0.9:
            return False
        far = sd < -t if side >= 0.9 else sd > t
    else:  # no cameras: the far side is the emptier one
        far = sd > t if (sd > t).sum() < (sd < -t).sum() else sd < -t
    if far.any():
        inside = _plane_footprint(xyz, plane["members"], plane["normal"], local)
        hidden = np.zeros_like(far)
        hidden[far] = inside(xyz[others[far]])
        far &= ~hidden
    return float(far.mean()) <= BOUNDING_FRAC


# ----------------------------------------------------------------------------------------------
# the segmentation


def segment_splats(splats, views, cfg, seed: int = 0) -> Segmentation3D:
    """The partitions of the module docstring for ``splats`` seen from ``views`` (``cfg``: the
    SupervisionConfig, keys ``geometry_*``)."""
    t0 = time.process_time()
    rng = np.random.default_rng(seed)
    xyz = splats.means.detach().double().numpy()
    N = xyz.shape[0]
    op = splats.opacities.detach().double().numpy()
    sc = splats.scales.detach().double().numpy()
    use = np.isfinite(xyz).all(axis=1) & np.isfinite(sc).all(axis=1) & (op >= MIN_OPACITY)
    idx = np.flatnonzero(use)
    s = cloud_spacing(xyz[idx], rng) if idx.size else 1.0
    idx = idx[sc[idx].max(axis=1) <= HUGE_FOOTPRINT * s]
    cameras = np.array([np.asarray(v.center, np.float64) for v in views]).reshape(-1, 3)
    n_use = int(idx.size)
    factors = sorted(cfg.geometry_radii)
    # every splat's own spacing (distance to its 4th nearest, at least s) and local plane; its plane
    # inlier distance is geometry_plane_tol times its spacing, so that a sparse, noisy background
    # plane keeps its splats and a dense object gives few away
    local = np.full(N, s)
    normals = np.zeros((N, 3))
    centres = np.zeros((N, 3))
    if n_use > 4:
        centres[idx], normals[idx], d4 = local_frames(xyz[idx])
        local[idx] = np.clip(d4, s, LOCAL_TOL_CAP * s)
    tol = cfg.geometry_plane_tol * local
    plane_args = {"spacing": s, "tol": tol, "normals": normals, "centres": centres, "rng": rng}

    # 1. support planes of the whole cloud; the bounding ones are the room's surfaces
    planes = find_planes(
        xyz,
        idx,
        min_count=max(MIN_CLUSTER, int(cfg.geometry_plane_min_frac * n_use)),
        max_planes=cfg.geometry_max_planes,
        **plane_args,
    )
    for p in planes:
        p["bounding"] = bounds_scene(p, xyz, idx, tol, local, cameras)
    bounding = [q for q in planes if q["bounding"]]
    up, up_from = (
        choose_up(views, bounding, cameras)
        if cfg.geometry_up == "floor"
        else (up_direction(views), "image up")
    )
    room = np.full(N, -1, np.int64)
    for k, p in enumerate(bounding):
        room[p["members"]] = k
    off_room = idx[room[idx] < 0]

    # 2. inner support surfaces: facing up, inside the clusters of what is off the room's surfaces
    inner: list[dict] = []
    if up is not None:
        inner = [p for p in planes if not p["bounding"] and abs(float(p["normal"] @ up)) > UP_COS]
        if cfg.geometry_inner_min_frac > 0 and off_room.size:
            taken = np.zeros(N, bool)
            for p in inner:
                taken[p["members"]] = True
            coarse = _relabel(linked_components(xyz[off_room], local[off_room], factors[-1:])[0], MIN_CLUSTER)
            for g in range(int(coarse.max()) + 1 if coarse.size else 0):
                members = off_room[(coarse == g) & ~taken[off_room]]
                if members.size < 3 * MIN_CLUSTER:
                    continue
                inner += find_planes(
                    xyz,
                    members,
                    min_count=max(MIN_CLUSTER, int(cfg.geometry_inner_min_frac * members.size)),
                    max_planes=2,
                    up=up,
                    **plane_args,
                )
    support = np.full(N, -1, np.int64)
    kept = []
    for p in inner:
        free = p["members"][support[p["members"]] < 0]
        if free.size >= MIN_CLUSTER:
            p["members"] = free
            support[free] = len(kept)
            kept.append(p)
    inner = kept
    if cfg.geometry_merge_pieces > 0 and len(inner) > 1:
        inner = _merge_pieces(xyz, inner, local, cfg.geometry_merge_pieces)
        for k, p in enumerate(inner):
            support[p["members"]] = k

    # 3. clusters of what is off every support surface; what stands on or hangs below each surface.
    # Only densely sampled splats are clustered: a textureless surface (a white table) is often a
    # sparse cloud of splats scattered in depth that would link everything standing on it
    dense = np.ones(N, bool)
    if cfg.geometry_dense > 0:
        dense = local <= cfg.geometry_dense * s
    if cfg.geometry_room_shell > 0 and bounding:
        # that scatter in front of (or behind) a bounding surface is the surface's own
        shell = idx[(room[idx] < 0) & (support[idx] < 0) & ~dense[idx]]
        _room_shell(xyz, shell, bounding, room, local, cameras, cfg.geometry_room_shell)
    # the bounding surfaces that face up or down (a floor; a ceiling) and the others (walls)
    floors = [k for k, p in enumerate(bounding) if up is not None and abs(float(p["normal"] @ up)) > UP_COS]
    plane_room = None
    if cfg.geometry_walls == "joined" and up is not None:
        walls = [k for k in range(len(bounding)) if k not in floors]
        if len(walls) > 1 and floors:  # a room's walls are one segment; each stays a proposal below it
            plane_room = room.copy()
            room = np.where(np.isin(room, walls[1:]), walls[0], room)
            _, inv = np.unique(room, return_inverse=True)
            room = np.where(room >= 0, inv.reshape(-1) - int((room < 0).any()), -1)
    off = idx[(room[idx] < 0) & (support[idx] < 0) & dense[idx]]
    fine = np.full(N, -1, np.int64)
    if off.size:
        fine[off] = _relabel(linked_components(xyz[off], local[off], factors[:1])[0], MIN_CLUSTER)
    tree = None
    if inner:
        adj = cluster_adjacency(xyz[off], local[off], fine[off], factors[-1])
        floor = None
        if cfg.geometry_grounded_roots and floors:
            floor = np.concatenate([bounding[k]["members"] for k in floors])
        tree = support_tree(
            xyz,
            inner,
            fine,
            adj,
            up,
            local,
            factors[-1],
            floor=floor,
            child_within=cfg.geometry_child_within,
            through=cfg.geometry_through,
        )

    # 4. the top level: room surfaces, the largest support groups, the other clusters
    top = np.full(N, -1, np.int64)
    k = 0
    if tree is not None:
        for root in tree["roots"]:
            top[tree["group_members"][root]] = k
            k += 1
    rest = idx[(room[idx] < 0) & (top[idx] < 0) & dense[idx]]
    if rest.size:
        comp = _relabel(linked_components(xyz[rest], local[rest], factors[-1:])[0], MIN_CLUSTER)
        top[rest] = np.where(comp >= 0, comp + k, -1)
    names = ["room", "top"]
    parts = [room, top]
    if plane_room is not None:
        names.append("room_planes")
        parts.append(plane_room)
    grounded = _grounded(xyz, top, room, local, factors[-1])
    scene_groups = _joined_tops(xyz, top, grounded, dense & (room < 0), local, factors[-1])
    if scene_groups is not None:
        names.insert(1, "scene")
        parts.insert(1, scene_groups)
    if tree is not None:
        for depth, layer in enumerate(tree["layers"]):
            if depth == 0:
                continue  # the roots are the segments of 'top'
            lab = np.full(N, -1, np.int64)
            for j, q in enumerate(layer):
                lab[tree["group_members"][q]] = j
            names.append(f"support_group_{depth}")
            parts.append(lab)
        hanging = np.where(support < 0, tree["objects"], -1)  # what hangs below a surface (a table's legs)
        names += ["support", "supported", "hanging"]
        parts += [support, tree["objects"], hanging]
    # 5. objects: clusters inside each top-level segment (so that they nest), at every factor
    objs = [np.full(N, -1, np.int64) for _ in factors]
    base = [0] * len(factors)
    for t in range(int(top.max()) + 1 if top.size else 0):
        members = np.flatnonzero((top == t) & (support < 0) & dense)
        if members.size < MIN_CLUSTER:
            continue
        for f, comp in enumerate(linked_components(xyz[members], local[members], factors)):
            comp = _relabel(comp, MIN_CLUSTER)
            objs[f][members] = np.where(comp >= 0, comp + base[f], -1)
            base[f] += int(comp.max()) + 1 if comp.size else 0
    for f, lab in zip(factors, objs):
        names.append(f"object_f{f:g}")
        parts.append(lab)
    # the sparse splats off the surfaces join the segments of their nearest dense splat when it is
    # within reach (DBSCAN's border points: they join a cluster but never link two) -- segments that
    # stand on a bounding surface excepted: there the sparse splats around them are the room's
    sparse = idx[~dense[idx] & (room[idx] < 0) & (support[idx] < 0)]
    core = idx[dense[idx] & (top[idx] >= 0)]
    core = core[~grounded[top[core]]] if grounded.size else core
    if sparse.size and core.size and cfg.geometry_border_reach > 0:
        from scipy.spatial import cKDTree

        d, j = cKDTree(xyz[core]).query(xyz[sparse], k=1)
        near = d <= cfg.geometry_border_reach * local[core[np.minimum(j, core.size - 1)]]
        src, dst = core[j[near]], sparse[near]
        for name, lab in zip(names, parts):
            if name not in ("room", "support"):
                lab[dst] = np.where(lab[dst] < 0, lab[src], lab[dst])

    labels = np.stack(parts).astype(np.int32)
    info = {
        "splats": int(N),
        "used": n_use,
        "spacing": s,
        "up": None if up is None else up.tolist(),
        "up_from": up_from if up is not None else "none",
        "planes": [
            {"size": int(p["members"].size), "bounding": bool(p["bounding"]), "normal": p["normal"].tolist()}
            for p in planes
        ],
        "inner_planes": [int(p["members"].size) for p in inner],
        "support_roots": [] if tree is None else [int(r) for r in tree["roots"]],
        "segments": {n: int(lab.max(initial=-1)) + 1 for n, lab in zip(names, labels)},
        "cpu_seconds": time.process_time() - t0,
    }
    return Segmentation3D(labels=labels, names=names, info=info)


def _merge_pieces(xyz, inner: list[dict], local, overlap: float) -> list[dict]:
    """Inner support surfaces that are pieces of one (a table top that what stands on it cuts in
    two): in one plane (normals within NORMAL_COS, each piece's splats within their plane tolerance
    of the other's plane, by the median) and with at least ``overlap`` of the smaller piece inside the
    larger's footprint. Returns the surfaces with such pieces joined (the larger piece's plane)."""
    n = len(inner)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    order = sorted(range(n), key=lambda i: -inner[i]["members"].size)
    for a_pos, a in enumerate(order):
        pa = inner[a]
        inside = None
        for b in order[a_pos + 1 :]:
            pb = inner[b]
            mb = pb["members"]
            if abs(float(pa["normal"] @ pb["normal"])) < NORMAL_COS:
                continue
            if np.median(np.abs(xyz[mb] @ pa["normal"] + pa["offset"]) / local[mb]) > 1.0:
                continue
            if inside is None:
                inside = _plane_footprint(xyz, pa["members"], pa["normal"], local)
            if float(np.mean(inside(xyz[mb]))) >= overlap:
                parent[find(b)] = find(a)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    out = []
    for root in sorted(groups, key=lambda r: min(groups[r])):
        members = np.concatenate([inner[i]["members"] for i in groups[root]])
        out.append({**inner[root], "members": members})
    return out


def _room_shell(xyz, cand, bounding, room, local, cameras, band: float) -> None:
    """The candidates ``cand`` (sparse splats off every surface) inside a bounding surface's footprint
    and within ``band`` of their own spacings in front of it (on the cameras' side), or anywhere
    behind it, join that surface in ``room`` (in place; the nearest surface when several)."""
    if cand.size == 0:
        return
    best = np.full(cand.size, np.inf)
    owner = np.full(cand.size, -1, np.int64)
    for k, p in enumerate(bounding):
        sd = _camera_side(p, cameras) * (xyz[cand] @ p["normal"] + p["offset"])  # positive: the cameras' side
        near = sd <= band * local[cand]
        if not near.any():
            continue
        ok = np.zeros(cand.size, bool)
        ok[near] = _plane_footprint(xyz, p["members"], p["normal"], local)(xyz[cand[near]])
        ok &= np.abs(sd) < best
        best[ok] = np.abs(sd[ok])
        owner[ok] = k
    room[cand[owner >= 0]] = owner[owner >= 0]


def _grounded(xyz, top, room, local, factor) -> np.ndarray:
    """bool [segments of ``top``]: the segment touches a surface bounding the scene (a floor)."""
    from scipy.spatial import cKDTree

    n_top = int(top.max()) + 1 if top.size else 0
    grounded = np.zeros(n_top, bool)
    on_room = np.flatnonzero(room >= 0)
    if on_room.size:
        tree = cKDTree(xyz[on_room])
        for t in range(n_top):
            pts = np.flatnonzero(top == t)
            if pts.size:
                reach = factor * local[pts]
                d, _ = tree.query(xyz[pts], k=1, distance_upper_bound=float(reach.max()))
                grounded[t] = bool((d <= reach).any())
    return grounded


def _joined_tops(xyz, top, grounded, pool, local, factor) -> np.ndarray | None:
    """Top-level segments that do not stand on a surface bounding the scene, joined where they link
    (two bricks side by side with tools across them, on a table the splats do not hold): int64 [N],
    or None when nothing is joined. Segments touching a bounding surface stay apart (a chair beside
    a table both stand on the floor)."""
    n_top = grounded.shape[0]
    if n_top < 2:
        return None
    free = np.flatnonzero(pool & (top >= 0) & ~grounded[np.maximum(top, 0)])
    if free.size == 0:
        return None
    comp = linked_components(xyz[free], local[free], [factor])[0]
    out = top.copy()
    joined = False
    for c in np.unique(comp):
        tops = np.unique(top[free[comp == c]])
        if tops.size > 1:
            out[np.isin(top, tops)] = n_top + int(c)
            joined = True
    if not joined:
        return None
    _, inv = np.unique(out, return_inverse=True)
    inv = inv.reshape(-1) - (1 if (out < 0).any() else 0)
    return np.where(out >= 0, inv, -1).astype(np.int64)


def _footprint(points2d: np.ndarray, margin: float):
    """A test "inside the convex hull of these 2D points, or within ``margin`` of one of them"."""
    from scipy.spatial import Delaunay, QhullError, cKDTree

    near = cKDTree(points2d)
    try:
        tri = Delaunay(points2d)
    except (QhullError, ValueError):
        tri = None

    def inside(q: np.ndarray) -> np.ndarray:
        d, _ = near.query(q, k=1, distance_upper_bound=margin)
        out = np.isfinite(d)
        if tri is not None:
            out |= tri.find_simplex(q) >= 0
        return out

    return inside


def support_tree(
    xyz,
    inner: list[dict],
    fine: np.ndarray,
    adjacency: list[set],
    up: np.ndarray,
    local: np.ndarray,
    factor: float,
    floor: np.ndarray | None = None,
    child_within: float = 0.0,
    through: bool = False,
):
    """What stands on and hangs below every inner support surface.

    Clusters (``fine`` int [N], -1: none; ``adjacency``: the clusters each links to at ``factor``)
    are tested against every surface. What stands on a surface touches it only at its foot (the top
    of a brick lying on a table does not touch the table), so a cluster stands on it when it does
    itself, or when it links to a cluster that stands on it and lies above and inside its footprint.
    A cluster *touches* a surface when one of its splats lies within ``factor`` times its own
    spacing of the surface's splats (or TOUCH_POINTS within twice that); it *stands on* it when it
    touches it, at least STAND_FRAC of its splats off the plane lie above it and at least half of
    them inside the surface's footprint (the convex hull of its splats in the plane, grown by
    FOOTPRINT_MARGIN spacings); it *hangs below* it (a table's legs) when it touches it, lies below
    and at least HANG_FRAC of it lies inside the footprint. A surface whose object (itself and what
    hangs below it) stands on another surface is that surface's child, unless it touches a splat of
    ``floor`` (indices of the scene's up-facing bounding surfaces; None: no such test): then it stands
    on the floor and is a root (a table touching the seat of a chair tucked under it is not the
    chair's child), and unless less than ``child_within`` of its own splats lie inside the other's
    footprint (a table top is not the child of a small seat below it). With ``through``, a cluster
    that touches a surface, lies HANG_FRAC inside its footprint and reaches both above and below it
    (THROUGH_FRAC of its splats off the plane on each side: a chair's back and rear legs, one
    piece through the seat's edge) belongs to the surface's object as what hangs below it does.
    Returns ``objects`` int64 [N]
    (surface k and what hangs below it: k), ``group_members`` (per surface: its object, what stands
    on it and the groups of its child surfaces), ``roots`` and ``layers`` (surfaces by depth).
    """
    from scipy.spatial import cKDTree

    N = xyz.shape[0]
    n_s = len(inner)
    n_c = int(fine.max()) + 1 if fine.size else 0
    frames = []
    for p in inner:
        m = p["members"]
        normal = p["normal"] if float(p["normal"] @ up) > 0 else -p["normal"]
        inside = _plane_footprint(xyz, m, normal, local)
        frames.append((normal, xyz[m].mean(axis=0), inside, cKDTree(xyz[m]), float(np.median(local[m]))))
    fine_of = [np.flatnonzero(fine == c) for c in range(n_c)]

    def relation(pts: np.ndarray, j: int, need_touch: bool = True) -> tuple[bool, bool]:
        normal, c0, inside, tree, lm = frames[j]
        if need_touch:
            reach = factor * np.maximum(local[pts], lm)
            d, _ = tree.query(xyz[pts], k=1, distance_upper_bound=2.0 * float(reach.max()))
            touch = int((d <= reach).sum()) >= 1 or int((d <= 2.0 * reach).sum()) >= TOUCH_POINTS
            if not touch:
                return False, False
        h = (xyz[pts] - c0) @ normal
        tol = local[pts]
        n_off = max(int((np.abs(h) > tol).sum()), 1)  # splats off the plane (not its edge)
        above, below = float((h > tol).sum()) / n_off, float((h < -tol).sum()) / n_off
        within = float(np.mean(inside(xyz[pts])))
        hang = below >= STAND_FRAC or (through and min(above, below) >= THROUGH_FRAC)
        return (above >= STAND_FRAC and within >= 0.5), (hang and within >= HANG_FRAC)

    rel = np.array([[relation(pts, j) for j in range(n_s)] for pts in fine_of], bool).reshape(n_c, n_s, 2)
    stands, hangs = rel[..., 0].copy(), rel[..., 1]
    for j in range(n_s):  # grow what stands on j through linked clusters above it
        todo = list(np.flatnonzero(stands[:, j]))
        while todo:
            c = todo.pop()
            for b in adjacency[c]:
                if not stands[b, j] and not hangs[b, j] and relation(fine_of[b], j, need_touch=False)[0]:
                    stands[b, j] = True
                    todo.append(b)
    plane_stands = np.zeros((n_s, n_s), bool)  # surface i's own splats stand on surface j
    plane_within = np.ones((n_s, n_s))  # the fraction of surface i's splats inside j's footprint
    for i, p in enumerate(inner):
        for j in range(n_s):
            if i != j:
                plane_stands[i, j] = relation(p["members"], j)[0]
                if child_within > 0:
                    plane_within[i, j] = float(np.mean(frames[j][2](xyz[p["members"]])))
    # the object of a surface: its splats and the fine clusters hanging below it (the first of several)
    objects = np.full(N, -1, np.int64)
    owner = np.array([int(np.flatnonzero(h)[0]) if h.any() else -1 for h in hangs], np.int64)
    for j, p in enumerate(inner):
        objects[p["members"]] = j
    for c in range(n_c):
        if owner[c] >= 0:
            objects[fine_of[c]] = owner[c]
    # surface i is a child of surface j when its object stands on j (the highest such j), unless
    # its object reaches the floor
    grounded = np.zeros(n_s, bool)
    if floor is not None and floor.size:  # the touch test of _grounded, per surface's object
        on_floor = np.full(N, -1, np.int64)
        on_floor[floor] = 0
        touched = _grounded(xyz, objects, on_floor, local, factor)
        grounded[: touched.size] = touched
    parent = np.full(n_s, -1, np.int64)
    for i in range(n_s):
        if grounded[i]:
            continue
        on = plane_stands[i].copy()
        for c in np.flatnonzero(owner == i):
            on |= stands[c]
        on &= plane_within[i] >= child_within
        on[i] = False
        if on.any():
            cands = np.flatnonzero(on)
            parent[i] = cands[int(np.argmax([float(frames[j][1] @ up) for j in cands]))]
    for i in range(n_s):  # break cycles (two surfaces standing on each other)
        seen, j = {i}, parent[i]
        while j >= 0:
            if j in seen:
                parent[i] = -1
                break
            seen.add(j)
            j = parent[j]
    kids = [[] for _ in range(n_s)]
    for i in range(n_s):
        if parent[i] >= 0:
            kids[parent[i]].append(i)
    group_members: dict[int, np.ndarray] = {}

    def gather(j: int) -> np.ndarray:
        parts = [np.flatnonzero(objects == j)]
        for c in np.flatnonzero(stands[:, j] & (owner < 0)):  # what stands on it (no surface's part)
            parts.append(fine_of[c])
        for i in kids[j]:
            parts.append(gather(i))
        group_members[j] = np.unique(np.concatenate(parts))
        return group_members[j]

    roots = [j for j in range(n_s) if parent[j] < 0]
    for r in roots:
        gather(r)
    # groups of one depth must not overlap: a cluster standing on two surfaces goes to the first
    layers, frontier = [], list(roots)
    while frontier:
        layers.append(frontier)
        frontier = [i for j in frontier for i in kids[j]]
    for layer in layers:
        seen = np.zeros(N, bool)
        for j in layer:
            g = group_members[j][~seen[group_members[j]]]
            group_members[j] = g
            seen[g] = True
    return {
        "objects": objects,
        "group_members": group_members,
        "roots": roots,
        "layers": layers,
    }


# ----------------------------------------------------------------------------------------------
# per view


def top_level_map(geometry) -> np.ndarray | None:
    """int32 [h, w]: the top-level 3D segment of every pixel (a surface bounding the scene, or a
    segment of the partition 'scene', or 'top' without it; -1: none), or None when the view has no
    such partitions."""
    names = list(geometry.partitions)
    if "room" not in names or not {"top", "scene"} & set(names):
        return None
    room = geometry.segments[names.index("room")].astype(np.int64)
    top = geometry.segments[names.index("scene" if "scene" in names else "top")].astype(np.int64)
    base = max(int(room.max()) + 1, 0) if room.size else 0
    return np.where(room >= 0, room, np.where(top >= 0, top + base, -1)).astype(np.int32)


def segment_masks(geometry, shape: tuple[int, int], min_area: float, max_area: float, dup_iou: float = 0.95):
    """The visible 3D segments of a view as a :class:`~h2g_points.supervision.leaves.ProposalSet` at
    ``shape`` (h, w): one mask per segment of every partition, those covering less than ``min_area``
    or more than ``max_area`` of the image dropped, and a mask whose IoU with an earlier one exceeds
    ``dup_iou`` dropped (nested partitions repeat many segments)."""
    import cv2

    from h2g_points.supervision.leaves import ProposalSet

    h, w = shape
    masks = []
    total = float(h * w)
    for seg in geometry.segments:
        if (seg.shape[0], seg.shape[1]) != (h, w):
            seg = cv2.resize(seg, (w, h), interpolation=cv2.INTER_NEAREST)
        ids, counts = np.unique(seg[seg >= 0], return_counts=True)
        for i, c in zip(ids.tolist(), counts.tolist()):
            if min_area <= c / total <= max_area:
                masks.append(seg == i)
    if not masks:
        return ProposalSet.from_masks(np.zeros((0, h, w), bool))
    props = ProposalSet.from_masks(np.stack(masks))
    A = props.members.astype(np.float64)
    area = A @ props.cell_areas().astype(np.float64)
    inter = (A * props.cell_areas()[None, :]) @ A.T
    iou = inter / np.maximum(area[:, None] + area[None, :] - inter, 1.0)
    keep = np.ones(props.n_masks, bool)
    for m in range(props.n_masks):
        if keep[m] and m:
            if (iou[m, :m][keep[:m]] > dup_iou).any():
                keep[m] = False
    return props.subset(keep)


def split_by_segments(props, top: np.ndarray, min_area: float, uncovered_only: bool = False):
    """The masks of ``props`` cut along the top-level map ``top`` (int [h, w]; -1: no segment, a
    region of its own): every 8-connected piece of a mask inside one segment, or inside the pixels
    no segment holds (only those with ``uncovered_only``), covering at least ``min_area`` of the
    image, as a :class:`~h2g_points.supervision.leaves.ProposalSet` (identical pieces once)."""
    import cv2

    from h2g_points.supervision.leaves import ProposalSet

    h, w = top.shape
    least = max(1, int(np.ceil(min_area * h * w)))
    pieces, seen = [], set()
    for mask in props.masks():
        for t in [-1] if uncovered_only else np.unique(top[mask]).tolist():
            part = (mask & (top == t)).astype(np.uint8)
            if int(part.sum()) < least:
                continue
            n, comp, stats, _ = cv2.connectedComponentsWithStats(part, connectivity=8)
            for k in range(1, n):
                if stats[k, cv2.CC_STAT_AREA] < least:
                    continue
                piece = comp == k
                key = np.packbits(piece).tobytes()
                if key not in seen:
                    seen.add(key)
                    pieces.append(piece)
    if not pieces:
        return ProposalSet.from_masks(np.zeros((0, h, w), bool))
    return ProposalSet.from_masks(np.stack(pieces))


def straddling(props, top: np.ndarray, keep_frac: float) -> np.ndarray:
    """bool [M]: masks of ``props`` that straddle top-level 3D segments: no segment of ``top``
    (int [h, w]; -1, no segment, counts as one: a textureless table the splats do not hold) holds
    ``keep_frac`` of their pixels."""
    cells = props.cells.ravel()
    t = top.ravel().astype(np.int64)
    ok = cells >= 0
    C = props.members.shape[1]
    T = int(t.max()) + 2 if t.size else 1
    hist = np.bincount(cells[ok] * T + (t[ok] + 1), minlength=C * T).reshape(C, T).astype(np.float64)
    per_mask = props.members.astype(np.float64) @ hist  # [M, T]; column 0: no segment
    total = per_mask.sum(axis=1)
    return per_mask.max(axis=1) < keep_frac * np.maximum(total, 1)
