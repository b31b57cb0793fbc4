"""Settings of both training stages and of the hierarchy losses (sections ``colour``, ``grouping``,
``loss``). Defaults are the paper's (appendix "Implementation details") where it gives them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from h2g_points.config.fields import check_choices
from h2g_points.errors import InputError


@dataclass
class ColourConfig:
    """Stage 1: fit the splats to the photos (L1 + D-SSIM)."""

    iterations: int = 3000
    image_scale: float = 0.5
    """Train on photos resized by this factor."""
    ssim_weight: float = 0.2
    lr_means: float = 1.6e-4
    """Learning rate of the means, times the scene extent (as in 3DGS)."""
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_colors: float = 2.5e-3
    densify: bool = True
    densify_from: int = 300
    densify_until: int = 2000
    densify_every: int = 100
    densify_grad_threshold: float = 1e-3
    """Average view-space positional gradient (NDC units) above which a splat is cloned or split.
    3DGS uses 2e-4 on its exact 2-D gradients; ours are estimated from the 3-D ones (``|dL/dmean| z/f``)
    and run higher (median ~3e-4 on the synthetic scenes after 100 iterations), hence 1e-3."""
    densify_max_growth: float = 0.25
    """One densification step adds at most this fraction of the current splats (largest gradients first)."""
    prune_opacity: float = 0.005
    max_splats: int = 300000
    checkpoint_every: int = 1000
    eval_every: int = 0
    """Report held-out PSNR every N iterations (0: at the end only)."""

    def validate(self) -> None:
        check_choices(self, "colour")
        for name in ("iterations", "densify_every", "max_splats"):
            if getattr(self, name) < 1:
                raise InputError(f"config key 'colour.{name}': expected >= 1, got {getattr(self, name)}")
        for name in ("densify_from", "densify_until", "checkpoint_every", "eval_every"):
            if getattr(self, name) < 0:
                raise InputError(f"config key 'colour.{name}': expected >= 0, got {getattr(self, name)}")
        if not 0 < self.image_scale <= 1:
            raise InputError(f"config key 'colour.image_scale': expected in (0, 1], got {self.image_scale}")
        if not 0 <= self.ssim_weight <= 1:
            raise InputError(f"config key 'colour.ssim_weight': expected in [0, 1], got {self.ssim_weight}")
        for name in (
            "lr_means",
            "lr_scales",
            "lr_quats",
            "lr_opacities",
            "lr_colors",
            "densify_grad_threshold",
        ):
            if not getattr(self, name) > 0:
                raise InputError(f"config key 'colour.{name}': expected > 0, got {getattr(self, name)}")
        if self.densify_max_growth < 0:
            raise InputError(
                f"config key 'colour.densify_max_growth': expected >= 0, got {self.densify_max_growth}"
            )
        if not 0 <= self.prune_opacity < 1:
            raise InputError(
                f"config key 'colour.prune_opacity': expected in [0, 1), got {self.prune_opacity}"
            )


@dataclass
class GroupingConfig:
    """Stage 2: per-splat tangent features trained with the hierarchy losses.

    The paper's values where it gives them (D = 256, 20k iterations of 8192 rays, Adam 1e-3 -> 1e-4
    with 1000 warm-up steps, weight decay 1e-6, clipping at 1.0). The rest was chosen on a synthetic
    tabletop scene (16 views, oracle and builtin supervision) by 3D Completeness; the measurements are
    in the training field notes (docs) and the defaults' docstrings below.
    """

    feature_dim: int = 256
    curvature: float = 1.0
    """Curvature c of the Lorentz model (not given by the paper; MERU learns c near 0.1..1; 1.0 here)."""
    iterations: int = 6000
    """Grouping iterations (the paper: 20000 of 8192 rays, for a hash grid). The per-splat table
    converges sooner: on the tumbler the training loss is flat from ~3000 on, and 6000 against 20000
    gave the same exported groups (synthetic seed 0, builtin: Completeness 0.631 / 0.789 against
    0.629 / 0.785, best group of any level 0.613 / 0.719 against 0.612 / 0.717, tabletop /
    cluttered; docs/METHOD.md section 3) in 30% of the time. ``--set grouping.iterations=20000``
    is the paper's."""
    rays_per_iter: int = 8192
    lr: float = 1e-3
    lr_final: float = 1e-4
    splat_lr_scale: float = 10.0
    """The per-splat table's learning rate is ``lr`` (and ``lr_final``) times this; the head's is ``lr``.
    The paper's rates are for a hash grid that every batch updates; a splat's row is updated only
    when a batch of its views draws one of its rays, ~1/views of the steps, so at 1x the features
    barely leave their initialisation (synthetic scene, 2000 iterations: 3D Completeness 0.51 at 1x,
    0.60 at 10x, 0.62 at 30x, the feature radius growing from 0.3 to 1.2 and 1.4)."""
    warmup: int = 1000
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    top_k: int = 8
    """Contributors per ray (the paper's high-weight sample set; 4 and 16 measured no better)."""
    min_alpha: float = 0.5
    """Rays are sampled among labelled pixels whose rendered alpha is at least this."""
    field: Literal["lifted", "table"] = "lifted"
    """The field the later stages render (evaluation, query, pictures): 'lifted' (every splat's vector
    read back from the supervised rays it renders, :mod:`h2g_points.train.lift`; the trained vector
    where it renders none) or 'table' (the trained per-splat vectors, the paper's field). On the
    synthetic scenes (oracle, 4 scenes) the lifted field raised 3D Completeness by 0.04-0.06 at
    every level (docs/METHOD.md)."""
    lift_weights: Literal["normalised", "rendered"] = "normalised"
    """The weight of ray r in splat i's lifted vector (:mod:`h2g_points.train.lift`): 'normalised'
    (``w_ri`` scaled so that the ray's top-K sum to one, as training composites) or 'rendered' (the
    compositing weight ``T_ri alpha_ri`` itself, the transpose of rendering: a ray on the faint rim of a
    large splat counts for what it draws of it). The supervised weight ``W_i`` counts normalised
    rays either way."""
    contributors: Literal["mean", "sample"] = "mean"
    """How a training ray's feature is formed from its top-K splats: 'mean' (the paper's weighted sum
    of the K vectors) or 'sample' (one of the K drawn with probability equal to its weight, so that
    every splat's own vector must carry its ray's label)."""
    head: Literal["none", "linear", "mlp"] = "linear"
    """Projection head G: 'none', 'linear' or 'mlp'. 'linear' with ``splat_dim`` 32: as good as free
    256-d vectors (and as 'mlp') on the synthetic scene, and the loss then runs on an isometric
    33-d copy of the features (see :meth:`~h2g_points.train.field.GroupingField.loss_features`)."""
    splat_dim: int = 32
    """Dimension of the per-splat vectors u_i (0: feature_dim). Smaller needs a head to feature_dim.
    16: 0.01 lower 3D Completeness, 64: 0.01 higher at 1.5x the time per iteration."""
    pool_per_view: int = 65536
    """Supervised rays kept per view (their top-K rendered once); 0 keeps all."""
    init_std: float = 0.01
    """Standard deviation of the initial per-splat vectors. Random directions of norm ~1 (0.1 in 256-d)
    dominate every ray's feature for thousands of steps (3D Completeness 0.17 after 300 iterations
    against 0.46 at 0.01); the leaf loss breaks the symmetry from a small start."""
    variant: Literal["hyperbolic", "euclidean"] = "hyperbolic"
    """'hyperbolic' (the method) or 'euclidean' (unit-sphere features with a contrastive loss)."""
    euclidean_temperature: float = 0.1
    checkpoint_every: int = 2000

    def validate(self) -> None:
        check_choices(self, "grouping")
        if self.curvature <= 0:
            raise InputError(f"config key 'grouping.curvature': expected > 0, got {self.curvature}")
        for name in ("lr", "lr_final", "splat_lr_scale", "init_std"):
            if not getattr(self, name) > 0:
                raise InputError(f"config key 'grouping.{name}': expected > 0, got {getattr(self, name)}")
        for name in ("feature_dim", "iterations", "rays_per_iter", "top_k"):
            if getattr(self, name) < 1:
                raise InputError(f"config key 'grouping.{name}': expected >= 1, got {getattr(self, name)}")
        if self.splat_dim < 0:
            raise InputError(f"config key 'grouping.splat_dim': expected >= 0, got {self.splat_dim}")
        for name in ("warmup", "pool_per_view", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise InputError(f"config key 'grouping.{name}': expected >= 0, got {getattr(self, name)}")
        for name in ("weight_decay", "grad_clip"):
            if getattr(self, name) < 0:
                raise InputError(f"config key 'grouping.{name}': expected >= 0, got {getattr(self, name)}")
        if not 0 <= self.min_alpha <= 1:
            raise InputError(f"config key 'grouping.min_alpha': expected in [0, 1], got {self.min_alpha}")
        if not self.euclidean_temperature > 0:
            raise InputError(
                f"config key 'grouping.euclidean_temperature': expected > 0, got {self.euclidean_temperature}"
            )


@dataclass
class LossConfig:
    """The hierarchy objective (paper Sec. 3.2), see :func:`h2g_points.train.losses.hierarchy_loss`:
    ``total = hierarchy_weight * (leaf_weight L_leaf + root_weight L_root + compact_weight L_comp
    + lca_weight L_LCA) + norm_weight L_norm``; the ``use_*`` switches drop a term (the ablations).

    The paper's "hierarchy loss is weighted by 0.5" is read as a factor on the four hierarchy terms
    together (with their relative weights 1.0 / 2.0 / 1.0 / 0.05), the max-norm regulariser outside.
    Values not given by the paper (compact_margin, max_norm, norm_weight, euclidean_margin) were
    chosen at curvature c = 1 on a toy hierarchy (14 leaves, 3 roots, free features, Adam): see the
    field notes. Distances are hyperbolic distances at the configured curvature.
    """

    hierarchy_weight: float = 0.5
    """The paper's "hierarchy loss is weighted by 0.5": multiplies the four hierarchy terms."""
    leaf_weight: float = 1.0
    """Leaf angle term (the paper gives no separate weight: 1.0 inside the hierarchy loss)."""
    root_weight: float = 2.0
    compact_weight: float = 1.0
    lca_weight: float = 0.05
    norm_weight: float = 0.1
    """Weight of the max-norm regulariser (outside hierarchy_weight). At 0.01 the squared hinge
    barely acts (on the toy the radius ran 0.4 past a max_norm of 1.5); 0.1 holds it within ~0.2."""
    tau_leaf: float = 0.22
    tau_root: float = 0.20
    tau_lca: float = 0.5
    compact_margin: float = 0.25
    """Compactness margin epsilon (hyperbolic distance; not given by the paper). At c = 1 trained leaf
    prototypes sit ~1.5-2 apart at radius ~1.5-2; rays inside 0.25 of their prototype are left to the
    angle losses. On the toy 0.25 gave tighter leaves (95th-percentile ray-prototype distance ~0.3)
    and wider gaps than 0.1 (the pull fights the angle term, whose angle is ill-conditioned right at
    the prototype) or 0.5 (~0.56)."""
    max_norm: float = 4.0
    """Max-norm regulariser: penalise ``ReLU(|log0(s)| - max_norm)^2``, the distance from the origin.
    Trained toy features sit at radius ~1.5-2.5, so 4 only stops drift; it also keeps space
    coordinates below sinh(4) ~ 27 at c = 1, where float32 pairwise angles stay accurate."""
    min_norm: float = 2.0
    """Leaf floor, not in the paper: penalise ``ReLU(min_norm - |log0(p_l)|)^2`` of every observed leaf
    prototype (weight ``min_norm_weight``), so that a leaf sits on the same shell whatever the depth
    of its tree. Without it the leaves of one-node trees (walls, floor) stay near the origin (radius
    ~1.0 against ~1.5 for objects) and so near everything. 0 (off) is the paper's objective; 2.0 was
    chosen on the synthetic presets against 1.5, 2.5 and 3.0 (docs/METHOD.md section 3)."""
    floor_on: Literal["prototypes", "rays"] = "prototypes"
    """What the leaf floor holds off the origin: the batch's leaf prototypes (the default) or every
    ray (``ReLU(min_norm - |log0(s_r)|)^2`` over the batch)."""
    min_norm_weight: float = 1.0
    """Weight of the leaf floor (outside hierarchy_weight, as the max-norm term): 1.0 against 0.3 and 3."""
    root_centroid: Literal["prototypes", "rays"] = "prototypes"
    """Root centroid: 'prototypes' (midpoint of leaf prototypes, the paper's text; every leaf counts
    once) or 'rays' (the midpoint of the root's rays, its formula)."""
    lca_triplets: int = 1024
    """Triplets sampled per batch for the LCA ordering loss."""
    lca_scope: Literal["forest", "scene"] = "forest"
    """Where LCA triplets come from: 'forest' (the paper: i, j and k under one tree of the image's
    forest) or 'scene' (the roots under one virtual scene root, so that k may also lie in another
    tree: two leaves of one root must meet deeper than a leaf of another root)."""
    euclidean_margin: float = 0.25
    """Compactness margin of the Euclidean variant: chord distance on the unit sphere (orthogonal
    leaves are 1.41 apart; 0.25 plays the part compact_margin plays in hyperbolic space)."""
    levels_weight: float = 0.0
    """Weight (inside hierarchy_weight) of the level-ball term, not in the paper
    (:mod:`h2g_points.train.loss_levels`): every level of the 2D forest a ball in the tangent space;
    0 is the paper's objective."""
    level_radii: list[float] = field(default_factory=lambda: [1.0, 0.35, 0.1])
    """Level-ball term: the radius of a level's groups around their centre, coarse to fine (tangent
    space units: the Completeness affinity exp(-d^2) is 0.99 at d = 0.1 and 0.001 at d = 2.6)."""
    level_separations: list[float] = field(default_factory=lambda: [4.5, 1.5, 0.5])
    """Level-ball term: the least distance between the centres of sibling groups at each level."""
    use_leaf: bool = True
    use_root: bool = True
    use_compact: bool = True
    use_lca: bool = True

    def validate(self) -> None:
        check_choices(self, "loss")
        for name in ("tau_leaf", "tau_root", "tau_lca"):
            if getattr(self, name) <= 0:
                raise InputError(f"config key 'loss.{name}': expected > 0, got {getattr(self, name)}")
        for name in (
            "hierarchy_weight",
            "leaf_weight",
            "root_weight",
            "compact_weight",
            "lca_weight",
            "norm_weight",
            "compact_margin",
            "max_norm",
            "min_norm",
            "min_norm_weight",
            "euclidean_margin",
            "levels_weight",
        ):
            if getattr(self, name) < 0:
                raise InputError(f"config key 'loss.{name}': expected >= 0, got {getattr(self, name)}")
        if len(self.level_radii) != len(self.level_separations) or not self.level_radii:
            raise InputError(
                "config keys 'loss.level_radii' and 'loss.level_separations': expected one value per level "
                f"each (same count, >= 1), got {self.level_radii} and {self.level_separations}"
            )
        if any(v <= 0 for v in [*self.level_radii, *self.level_separations]):
            raise InputError(
                f"config keys 'loss.level_radii' and 'loss.level_separations': expected values > 0, "
                f"got {self.level_radii} and {self.level_separations}"
            )
        if self.lca_triplets < 0:
            raise InputError(f"config key 'loss.lca_triplets': expected >= 0, got {self.lca_triplets}")
