"""Settings of scene loading and splat initialisation (section ``scene``)."""

from __future__ import annotations

from dataclasses import dataclass

from h2g_points.errors import InputError


@dataclass
class SceneConfig:
    max_side: int = 0
    """Resize every view so that its longer side is at most this many pixels (0: keep)."""
    downscale: float = 1.0
    """Divide image sizes and intrinsics by this factor (applied before ``max_side``)."""
    work_side: int = 1024
    """The working resolution: supervision and both training stages see the views with their longer
    side at most this many pixels (the colour stage then at ``colour.image_scale`` of it); export
    renders and evaluation keep the views' size (after ``max_side``). 0: the views' size everywhere.
    A 1440x1920 phone photo is worked on at 768x1024 (colour stage 384x512); the tumbler's 800x600
    is not resized."""
    holdout_every: int = 8
    """Every N-th view (sorted by name; indices 0, N, 2N, ...) is held out for evaluation; 0 holds out none."""
    skip_missing: bool = False
    """Go on without images that the model lists but the folder lacks (default: an error)."""
    # splat initialisation from the sparse points
    init_min_track_length: int = 2
    """Drop sparse points seen in fewer images."""
    init_max_error: float = 0.0
    """Drop sparse points with a larger mean reprojection error in pixels (0: keep all)."""
    init_outlier_neighbors: int = 16
    """Neighbours of the statistical outlier filter (0: no filter)."""
    init_outlier_std: float = 3.0
    """A point whose mean neighbour distance exceeds mean + this many std is dropped."""
    init_opacity: float = 0.1
    init_knn: int = 3
    """Initial isotropic scale: mean distance to this many nearest neighbours."""
    densify_to: int = 20000
    """Add samples between neighbouring points until there are this many (0: none). Sparse models of
    a few thousand points (tumbler: 9262) cover the surfaces poorly; larger models are left as they are."""
    max_splats: int = 0
    """Keep at most this many initial splats (random subset, 0: all)."""

    def validate(self) -> None:
        if self.max_side < 0:
            raise InputError(f"config key 'scene.max_side': expected >= 0, got {self.max_side}")
        if self.work_side < 0:
            raise InputError(f"config key 'scene.work_side': expected >= 0, got {self.work_side}")
        if self.downscale <= 0:
            raise InputError(f"config key 'scene.downscale': expected > 0, got {self.downscale}")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise InputError(
                f"config key 'scene.holdout_every': expected 0 or >= 2, got {self.holdout_every}"
            )
        if not 0.0 < self.init_opacity < 1.0:
            raise InputError(f"config key 'scene.init_opacity': expected in (0, 1), got {self.init_opacity}")
        for key in ("init_min_track_length", "init_outlier_neighbors", "densify_to", "max_splats"):
            if getattr(self, key) < 0:
                raise InputError(f"config key 'scene.{key}': expected >= 0, got {getattr(self, key)}")
        if self.init_max_error < 0:
            raise InputError(f"config key 'scene.init_max_error': expected >= 0, got {self.init_max_error}")
        if self.init_outlier_std <= 0:
            raise InputError(
                f"config key 'scene.init_outlier_std': expected > 0, got {self.init_outlier_std}"
            )
        if self.init_knn < 1:
            raise InputError(f"config key 'scene.init_knn': expected >= 1, got {self.init_knn}")
