"""Settings of the 2D hierarchy supervision (section ``supervision``; paper Sec. 3.1, appendix A).

Real checkpoints (none ship with the package; download them yourself, e.g. with
``huggingface-cli download facebook/sam-vit-huge --local-dir ckpt/sam-vit-huge``):

- SAM: ``facebook/sam-vit-huge`` (the paper's ViT-H) or ``facebook/sam-vit-base`` (faster); set
  ``supervision.proposals=sam`` and ``supervision.sam_checkpoint=ckpt/sam-vit-huge``.
- DINO: ``facebook/dinov3-vitb16-pretrain-lvd1689m`` (the paper's DINOv3; gated, accept the licence
  on Hugging Face first) or ``facebook/dinov2-base``; set ``supervision.descriptors=dino`` and
  ``supervision.dino_checkpoint=ckpt/dinov2-base``.

Both need the ``models`` extra (``pip install 'h2g-points[models]'``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from h2g_points.config.fields import check_choices
from h2g_points.errors import InputError

ProposalSource = Literal["builtin", "sam", "folder", "oracle"]
DescriptorSource = Literal["builtin", "dino", "folder"]
TreeMode = Literal["auto", "spectral", "containment", "nesting"]
PROPOSAL_SOURCES = get_args(ProposalSource)
DESCRIPTOR_SOURCES = get_args(DescriptorSource)
TREE_MODES = get_args(TreeMode)


@dataclass
class SupervisionConfig:
    proposals: ProposalSource = "builtin"
    """Mask proposal source: 'builtin' (no weights), 'sam' (local checkpoint), 'folder', 'oracle'."""
    proposals_path: str = ""
    """Folder of precomputed masks ('folder' source): per image <stem>.json (SAM's records, RLE or
    boolean 'segmentation'), <stem>.npz ('masks' bool [M,H,W]) or a folder <stem>/ of PNG masks."""
    sam_checkpoint: str = ""
    """Local folder of a transformers SamModel checkpoint ('sam' source), e.g. facebook/sam-vit-huge."""
    sam_points_per_side: int = 32
    sam_points_per_batch: int = 64
    sam_pred_iou_thresh: float = 0.88
    sam_stability_score_thresh: float = 0.95
    sam_stability_score_offset: float = 1.0
    sam_box_nms_thresh: float = 0.7
    sam_min_mask_region_area: int = 100
    descriptors: DescriptorSource = "builtin"
    """Region descriptor source: 'builtin' (no weights), 'dino' (local checkpoint), 'folder'."""
    descriptors_path: str = ""
    """Folder of precomputed feature maps ('folder' descriptors): <stem>.npy [h,w,D] or <stem>.npz
    with 'features' [h,w,D], any grid size (mapped onto the image by relative position)."""
    dino_checkpoint: str = ""
    """Local folder of a transformers Dinov2Model or DINOv3ViTModel checkpoint."""
    dino_max_side: int = 448
    """Longer side of the image fed to DINO (rounded to the patch size)."""
    model_device: str = "cpu"
    """Torch device for the SAM and DINO models ('cpu', 'cuda', 'auto': cuda when available)."""
    builtin_work_side: int = 400
    """'builtin' proposals: longer side of the working image for over-segmentation and merging."""
    builtin_segment_scale: float = 60.0
    """'builtin' proposals: Felzenszwalb scale of the base over-segmentation (at the working size)."""
    builtin_levels: list[int] = field(default_factory=lambda: [64, 32, 16, 8])
    """'builtin' proposals: region counts at which the merge hierarchy is cut into proposals."""
    builtin_strategies: list[Literal["boundary", "appearance"]] = field(
        default_factory=lambda: ["boundary", "appearance"]
    )
    """'builtin' proposals: merge criteria, each a hierarchy of its own; two give overlapping masks as
    SAM's are ('boundary': edge strength first; 'appearance': colour and texture histograms first)."""
    builtin_min_area: float = 0.002
    """'builtin' proposals: smallest proposal as a fraction of the image area."""
    builtin_max_area: float = 0.95
    """'builtin' proposals: larger regions (nearly the whole image) are not proposals."""
    geometry: bool = True
    """Use the colour stage's fitted splats (``WORK/colour/splats.npz``) when they exist: per-view depth
    and normals, geometry in the region merging, 3D proposals and geometric descriptors (each switched
    by the ``geometry_*`` keys below). ``h2g-points run`` fits the splats before the supervision; a
    ``supervise`` without fitted splats falls back to the image-only cues and says so."""
    geometry_with_given: bool = False
    """Also use the geometry with proposals given from outside ('sam', 'folder', 'oracle'): the 3D
    proposals are added to the given masks and the geometric block to their descriptors. Off by
    default: on the synthetic scenes with oracle proposals it lowered the exported groups (point mIoU
    at any named level 0.821 -> 0.780 on tabletop, 0.771 -> 0.751 on cluttered, 3 seeds each;
    docs/METHOD.md section 2)."""
    geometry_edges: bool = True
    """'builtin' proposals: depth jumps and normal creases join colour edges in the merging's boundary
    criterion; superpixels are cut at depth jumps, and regions are not merged across one unless their
    colours strongly agree (``geometry_jump_agree``)."""
    geometry_proposals3d: bool = True
    """Add the 3D proposals (support planes, clusters at ``geometry_radii``; h2g_points.supervision.
    proposals3d) rendered into every view, to any proposal source."""
    geometry_descriptors: bool = True
    """Append the geometric block to the descriptors (mean normal, depth spread, 3D centroid and extent
    of the leaf's back-projected pixels); with 'dino' / 'folder' descriptors the two are concatenated."""
    geometry_normals: Literal["depth", "splats"] = "splats"
    """Per-pixel normals from the rendered depth map ('depth') or the splats' shortest axes ('splats')."""
    geometry_jump: float = 0.1
    """A depth jump: the log depth changes by more than this within 3x3 pixels (a relative jump of ~10%)."""
    geometry_jump_agree: float = 0.85
    """Regions across a depth jump merge only when their colour histograms intersect by more than this."""
    geometry_crease_deg: float = 30.0
    """A normal crease of this angle costs as much as the strongest colour edge."""
    geometry_depth_weight: float = 1.0
    """Weight of the depth jumps in the boundary criterion (the colour edges weigh 1)."""
    geometry_crease_weight: float = 1.0
    """Weight of the normal creases in the boundary criterion."""
    geometry_straddle: float = 0.9
    """'builtin' proposals with the 3D proposals on: an image proposal is kept only when this fraction
    of its pixels lies in one top-level 3D segment (a surface bounding the scene, a support group, a
    free cluster; pixels without a segment count as one); 0: keep all. Measured on the synthetic
    tabletop (seed 0; root precision / 2D tree ceiling at the group level): 0 0.77 / 0.82, 0.8 0.92 /
    0.76, 0.9 0.95 / 0.77, 0.95 0.95 / 0.78."""
    geometry_straddled: Literal["drop", "split", "uncovered"] = "uncovered"
    """What becomes of a straddling image proposal: 'drop' it; 'split' it into its connected pieces
    inside each top-level 3D segment and inside the pixels no segment holds; 'uncovered': only the
    latter pieces (the part of a colour region that the 3D segmentation left out: a textureless
    wall, the plain side of an object). Pieces under ``builtin_min_area`` are dropped. Measured
    (docs/METHOD.md section 2): on DTU scan37 'drop' lowered the coarse foreground group to 0.83 IoU
    ('uncovered' 0.90) because the white table, with no proposal of its own, went with the bricks;
    'split' doubles the groups per level on the synthetic scenes."""
    geometry_fill_holes: float = 0.1
    """Fill the holes of the top-level 3D segments in every view: a pixel no top-level segment holds,
    inside a segment's outline (its mask closed with a disc of this fraction of the view's shorter
    side, holes filled) and reached from it without a depth jump or a normal crease, joins it (the
    plain, sparsely splatted middle of an object; h2g_points.supervision.geometry.fill_segment_holes);
    0: off. Measured with ``geometry_dense`` (its numbers); alone, at ``geometry_dense`` 3: 3D
    Completeness 0.712 / 0.728 (tabletop / cluttered) against 0.716 / 0.726 without."""
    geometry_descriptor_weight: float = 1.0
    """Weight of the geometric descriptor block (colour 1, texture and position 0.6)."""
    geometry_radii: list[float] = field(default_factory=lambda: [1.5, 2.0, 3.0])
    """3D clusters: two splats link when closer than this factor times the smaller of their own
    spacings (distance to the 4th nearest splat); one nested partition per factor, the largest also
    for the top level and the support tree."""
    geometry_dense: float = 4.0
    """3D clusters: only splats whose own spacing is at most this many times the cloud's spacing are
    clustered (a textureless surface is a sparse scatter of splats that links everything); 0: all.
    Measured on the supervision alone (root precision at the group level, synthetic seed 0 / the best
    3D segment's IoU with DTU scan37's foreground masks): 3: tabletop 0.95, cluttered 0.97, DTU 0.88;
    4: 0.96, 0.87, 0.88; 5: 0.96, 0.86, 0.85. The tumbler (white, before a white wall) holds together
    from 4 on. Through to the exported groups, 4 with ``geometry_fill_holes`` 0.1 and
    ``geometry_straddled: uncovered`` against 3 without them (docs/METHOD.md section 2, 3 seeds
    each): root precision 0.81 / 0.92 against 0.82 / 0.94 (tabletop / cluttered), 3D Completeness
    0.725 / 0.749 against 0.716 / 0.726, the best exported group of any level 0.631 / 0.686 against
    0.627 / 0.682, more groups per level on the tabletop; the tumbler with its lid becomes one group,
    DTU's coarse foreground group goes from 0.930 to 0.901 IoU."""
    geometry_border_reach: float = 0.0
    """3D clusters: a sparse splat (one that ``geometry_dense`` leaves out) off every surface joins
    the segments of its nearest densely sampled splat when that splat lies within this many of the
    dense splat's spacings, as DBSCAN's border points join a cluster without linking two; segments
    standing on a surface that bounds the scene take none (the sparse splats around them are the
    room's). 0 (the default): none join. On DTU scan37 the border is a halo of white table around
    the bricks: with the export's default ``level_scope: both`` the coarse foreground group reaches
    0.899 at 0 and 0.853 at 2 (docs/METHOD.md section 2); the synthetic scenes do not change."""
    geometry_up: Literal["floor", "image"] = "floor"
    """3D segmentation: world up is the cameras' image up (minus their mean image-down axis:
    'image'), or the first of image up, left, right and down that a surface bounding the scene faces
    as a floor ('floor': photos stored a quarter turn off, as the tumbler's are; there 'image' put
    up 87 degrees from the table's normal). The synthetic scenes and DTU scan37: the same up."""
    geometry_merge_pieces: float = 0.3
    """Support surfaces inside: two in one plane are one surface when at least this fraction of the
    smaller lies inside the larger's footprint (a table top cut in two by what stands on it); 0: off.
    On synthetic tabletop seed 2 (two pieces, two roots) the tabletop's 3 seeds: 3D Completeness
    0.719 -> 0.753 (docs/METHOD.md section 2)."""
    geometry_through: bool = True
    """Support tree: a cluster that touches a surface, lies inside its footprint and reaches both
    above and below it (a chair's back and rear legs, one piece through the seat's edge) is part of
    the surface's object, as what hangs below it is; False: such a cluster is a segment of its own.
    Measured with the room's rules (docs/METHOD.md section 2, builtin, 3 seeds, any level / same
    level / 3D Completeness): tabletop 0.705 / 0.629 / 0.697 -> 0.717 / 0.644 / 0.719."""
    geometry_room_shell: float = 1.0
    """3D segmentation: a sparse splat (one that ``geometry_dense`` leaves out) off every surface,
    inside a bounding surface's footprint and within this many of its own spacings in front of it
    (or anywhere behind it), joins that surface (the scatter of splats before a textureless wall);
    0: off. Builtin tabletop, 3 seeds (docs/METHOD.md section 2), with the other room rules on, best
    exported group at any level / same level / coarse groups: 0 0.695 / 0.623 / 14.7, 1 0.735 /
    0.654 / 6.3, 2 0.730 / 0.633 / 5.3."""
    geometry_walls: Literal["apart", "joined"] = "joined"
    """3D segmentation: the bounding surfaces that do not face up or down (a room's walls) are one
    segment ('joined', each wall still a proposal of its own below it; only in a room with a floor)
    or one each ('apart'). Builtin tabletop with the room shell, 3 seeds: coarse groups 14.7 -> 8.3
    (the truth: 5), best exported group at any level 0.638 -> 0.705 (docs/METHOD.md section 2)."""
    geometry_plane_tol: float = 1.0
    """Support planes: inlier distance in spacings."""
    geometry_plane_min_frac: float = 0.02
    """Support planes of the whole cloud: the smallest plane as a fraction of the splats."""
    geometry_inner_min_frac: float = 0.15
    """Support surfaces inside a group (a table top): the smallest as a fraction of the group; 0: none."""
    geometry_max_planes: int = 12
    """Support planes of the whole cloud: at most this many. 8 (the default until 2026-12-25) left a
    wall of synthetic tabletop seed 2 unfound (the floor, three walls, two pieces of the table top, a
    seat and a spurious diagonal plane came first) and every cluttered seed stopped at 8; builtin, 3
    seeds, best exported group at any level / same level / coarse groups: tabletop 0.726 / 0.651 /
    8.0 -> 0.735 / 0.654 / 6.3 (the truth: 5), cluttered 0.704 / 0.651 / 12.3 -> 0.713 / 0.659 / 12.0
    (8); DTU scan37 and the tumbler find fewer than 8 and do not change."""
    geometry_grounded_roots: bool = True
    """Support tree: a surface whose object (itself and what hangs below it) reaches a floor (an
    up-facing surface bounding the scene) stands on that floor and is a root, never the child of
    another inner surface it happens to touch (a table whose top touches the seat of a chair tucked
    under it). False: any surface may be a child (the rule before 2026-12-25)."""
    geometry_child_within: float = 0.5
    """Support tree: a surface is another's child only when at least this fraction of its own splats
    lie inside the other's footprint (as for anything standing on a surface); 0: no test (the rule
    before 2026-12-25, under which a piece of a table top became the child of a chair's seat below
    it through a cluster linked to the chair's back)."""
    containment: float = 0.8
    """A mask's parent is the smallest larger proposal containing more than this fraction of it."""
    closing_kernel: int = 5
    """Morphological closing of each leaf (pixels, odd; 0 or 1: none)."""
    min_leaf_area: int = 64
    """Connected leaf components smaller than this (pixels at processing size) are dropped."""
    tree_mode: TreeMode = "auto"
    """'spectral' (the paper): per root group, recursive spectral bisection over all its leaves.
    'containment': the proposals' containment forest above the leaves, spectral bisection only among
    the children of one proposal. 'nesting': the containment forest as given, a proposal with many
    children one node over all of them (see h2g_points.supervision.build.build_forest). 'auto' (the
    default): 'nesting' for masks given from outside with their levels ('folder', 'oracle'),
    'spectral' for 'builtin' and 'sam' (:meth:`resolved_tree_mode`). Measured through to the
    exported groups with oracle masks (docs/METHOD.md section 2; any / same named level, tabletop and
    cluttered): spectral 0.821 / 0.781 and 0.769 / 0.719, containment 0.830 / 0.792 and 0.783 /
    0.732, nesting 0.823 / 0.811 and 0.774 / 0.749 with group counts per level within 1.5x of the
    truth's; with builtin proposals containment is behind spectral (0.556 / 0.408 against 0.573 /
    0.473). 'sam' keeps the paper's mode: no checkpoint can be measured here."""
    flatten_gap: float = 0.0
    """Merge an internal node into its parent when their heights differ by less than this (0: binary trees)."""
    max_side: int = 0
    """Process images at this longer side (0: the scene's size); label maps are resized back."""
    views: Literal["all", "train"] = "all"
    """Which views get supervision: 'all' or 'train' (the scene's training views)."""
    preview: bool = True
    """Write WORK/supervision/preview/<stem>.png (leaves coloured by tree) for a person to look at."""
    workers: int = 2
    """Worker processes (images in parallel); 0 or 1: in this process."""

    def resolved_tree_mode(self) -> str:
        """The tree mode :func:`h2g_points.supervision.build.build_forest` runs: ``tree_mode``, with
        'auto' read as 'nesting' for the 'folder' and 'oracle' proposals and 'spectral' otherwise."""
        if self.tree_mode != "auto":
            return self.tree_mode
        return "nesting" if self.proposals in ("folder", "oracle") else "spectral"

    def validate(self) -> None:
        def bad(key: str, expected: str, got) -> InputError:
            return InputError(f"config key 'supervision.{key}': expected {expected}, got {got!r}")

        check_choices(self, "supervision")
        if not 0.0 < self.containment <= 1.0:
            raise bad("containment", "a number in (0, 1]", self.containment)
        for key in ("sam_points_per_side", "sam_points_per_batch", "dino_max_side", "builtin_work_side"):
            if getattr(self, key) <= 0:
                raise bad(key, "a positive integer", getattr(self, key))
        for key in ("closing_kernel", "min_leaf_area", "max_side", "workers", "sam_min_mask_region_area"):
            if getattr(self, key) < 0:
                raise bad(key, "an integer >= 0", getattr(self, key))
        if self.flatten_gap < 0:
            raise bad("flatten_gap", "a number >= 0", self.flatten_gap)
        if self.builtin_segment_scale <= 0:
            raise bad("builtin_segment_scale", "a positive number", self.builtin_segment_scale)
        if not self.builtin_levels or any(k < 1 for k in self.builtin_levels):
            raise bad("builtin_levels", "a non-empty list of region counts >= 1", self.builtin_levels)
        if not self.builtin_strategies:
            raise bad(
                "builtin_strategies", "a non-empty list of 'boundary' / 'appearance'", self.builtin_strategies
            )
        if not 0.0 <= self.builtin_min_area < self.builtin_max_area <= 1.0:
            raise bad(
                "builtin_min_area/builtin_max_area",
                "0 <= min < max <= 1",
                (self.builtin_min_area, self.builtin_max_area),
            )
        for key in ("geometry_jump", "geometry_crease_deg", "geometry_plane_tol"):
            if not getattr(self, key) > 0:
                raise bad(key, "a positive number", getattr(self, key))
        for key in ("geometry_depth_weight", "geometry_crease_weight", "geometry_descriptor_weight"):
            if getattr(self, key) < 0:
                raise bad(key, "a number >= 0", getattr(self, key))
        for key in (
            "geometry_jump_agree",
            "geometry_straddle",
            "geometry_fill_holes",
            "geometry_plane_min_frac",
            "geometry_inner_min_frac",
            "geometry_child_within",
            "geometry_merge_pieces",
        ):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise bad(key, "a number in [0, 1]", getattr(self, key))
        if not self.geometry_radii or any(not r > 0 for r in self.geometry_radii):
            raise bad("geometry_radii", "a non-empty list of positive numbers", self.geometry_radii)
        if not self.geometry_border_reach >= 0:
            raise bad("geometry_border_reach", "a number >= 0", self.geometry_border_reach)
        if not self.geometry_room_shell >= 0:
            raise bad("geometry_room_shell", "a number >= 0", self.geometry_room_shell)
        if self.geometry_dense < 0:
            raise bad("geometry_dense", "a number >= 0", self.geometry_dense)
        if self.geometry_max_planes < 0:
            raise bad("geometry_max_planes", "an integer >= 0", self.geometry_max_planes)
        if self.model_device not in ("cpu", "cuda", "auto") and not self.model_device.startswith("cuda:"):
            raise bad("model_device", "'cpu', 'cuda', 'cuda:N' or 'auto'", self.model_device)
