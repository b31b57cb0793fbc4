"""Settings of the 2D hierarchy supervision (section ``supervision``; paper Sec. 3.1, appendix A)."""

from __future__ import annotations

from dataclasses import dataclass

from h2g_points.errors import InputError


@dataclass
class SupervisionConfig:
    proposals: str = "builtin"
    """Mask proposal source: 'builtin' (no weights), 'sam' (local checkpoint), 'folder', 'oracle'."""
    proposals_path: str = ""
    """Folder of precomputed masks ('folder' source)."""
    sam_checkpoint: str = ""
    """Local folder of a transformers SamModel checkpoint ('sam' source)."""
    sam_points_per_side: int = 32
    sam_points_per_batch: int = 64
    sam_pred_iou_thresh: float = 0.88
    sam_stability_score_thresh: float = 0.95
    sam_stability_score_offset: float = 1.0
    sam_box_nms_thresh: float = 0.7
    sam_min_mask_region_area: int = 100
    descriptors: str = "builtin"
    """Region descriptor source: 'builtin' (no weights), 'dino' (local checkpoint), 'folder'."""
    descriptors_path: str = ""
    dino_checkpoint: str = ""
    """Local folder of a transformers Dinov2Model or DINOv3ViTModel checkpoint."""
    dino_max_side: int = 448
    containment: float = 0.8
    """A mask's parent is the smallest larger proposal containing more than this fraction of it."""
    closing_kernel: int = 5
    """Morphological closing of each leaf (pixels, odd; 0 or 1: none)."""
    min_leaf_area: int = 64
    """Connected leaf components smaller than this (pixels at processing size) are dropped."""
    flatten_gap: float = 0.0
    """Merge an internal node into its parent when their heights differ by less than this (0: binary trees)."""
    max_side: int = 0
    """Process images at this longer side (0: the scene's size); label maps are resized back."""
    workers: int = 2
    """Worker processes (images in parallel)."""

    def validate(self) -> None:
        if self.proposals not in ("builtin", "sam", "folder", "oracle"):
            raise InputError(
                f"config key 'supervision.proposals': expected 'builtin', 'sam', 'folder' or 'oracle', got {self.proposals!r}"
            )
        if self.descriptors not in ("builtin", "dino", "folder"):
            raise InputError(
                f"config key 'supervision.descriptors': expected 'builtin', 'dino' or 'folder', got {self.descriptors!r}"
            )
        if not 0.0 < self.containment <= 1.0:
            raise InputError(
                f"config key 'supervision.containment': expected in (0, 1], got {self.containment}"
            )
