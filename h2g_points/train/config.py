"""Settings of both training stages and of the hierarchy losses (sections ``colour``, ``grouping``,
``loss``). Defaults are the paper's (appendix "Implementation details") where it gives them."""

from __future__ import annotations

from dataclasses import dataclass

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
    densify_grad_threshold: float = 2e-4
    prune_opacity: float = 0.005
    max_splats: int = 300000
    checkpoint_every: int = 1000
    eval_every: int = 0
    """Report held-out PSNR every N iterations (0: at the end only)."""


@dataclass
class GroupingConfig:
    """Stage 2: per-splat tangent features trained with the hierarchy losses."""

    feature_dim: int = 256
    curvature: float = 1.0
    """Curvature c of the Lorentz model (not given by the paper; MERU learns c near 0.1..1; 1.0 here)."""
    iterations: int = 20000
    rays_per_iter: int = 8192
    lr: float = 1e-3
    lr_final: float = 1e-4
    warmup: int = 1000
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    top_k: int = 8
    """Contributors per ray (the paper's high-weight sample set)."""
    min_alpha: float = 0.5
    """Rays are sampled among labelled pixels whose rendered alpha is at least this."""
    head: str = "none"
    """Projection head G: 'none', 'linear' or 'mlp'."""
    splat_dim: int = 0
    """Dimension of the per-splat vectors u_i (0: feature_dim). Smaller needs a head to feature_dim."""
    pool_per_view: int = 65536
    """Supervised rays kept per view (their top-K rendered once); 0 keeps all."""
    init_std: float = 0.1
    variant: str = "hyperbolic"
    """'hyperbolic' (the method) or 'euclidean' (unit-sphere features with a contrastive loss)."""
    euclidean_temperature: float = 0.1
    checkpoint_every: int = 2000

    def validate(self) -> None:
        if self.curvature <= 0:
            raise InputError(f"config key 'grouping.curvature': expected > 0, got {self.curvature}")
        if self.head not in ("none", "linear", "mlp"):
            raise InputError(
                f"config key 'grouping.head': expected 'none', 'linear' or 'mlp', got {self.head!r}"
            )
        if self.variant not in ("hyperbolic", "euclidean"):
            raise InputError(
                f"config key 'grouping.variant': expected 'hyperbolic' or 'euclidean', got {self.variant!r}"
            )


@dataclass
class LossConfig:
    """The hierarchy objective (paper Sec. 3.2); switches off a term for the ablations."""

    hierarchy_weight: float = 0.5
    leaf_weight: float = 1.0
    root_weight: float = 2.0
    compact_weight: float = 1.0
    lca_weight: float = 0.05
    norm_weight: float = 0.01
    tau_leaf: float = 0.22
    tau_root: float = 0.20
    tau_lca: float = 0.5
    compact_margin: float = 0.1
    """Compactness margin epsilon in hyperbolic distance (not given by the paper)."""
    max_norm: float = 4.0
    """Max-norm regulariser: penalise tangent norms |log0(s)| above this."""
    root_centroid: str = "prototypes"
    """Root centroid: 'prototypes' (midpoint of leaf prototypes, the paper's text) or 'rays' (its formula)."""
    lca_triplets: int = 1024
    """Triplets sampled per batch for the LCA ordering loss."""
    use_leaf: bool = True
    use_root: bool = True
    use_compact: bool = True
    use_lca: bool = True

    def validate(self) -> None:
        if self.root_centroid not in ("prototypes", "rays"):
            raise InputError(
                f"config key 'loss.root_centroid': expected 'prototypes' or 'rays', got {self.root_centroid!r}"
            )
        for name in ("tau_leaf", "tau_root", "tau_lca"):
            if getattr(self, name) <= 0:
                raise InputError(f"config key 'loss.{name}': expected > 0, got {getattr(self, name)}")
