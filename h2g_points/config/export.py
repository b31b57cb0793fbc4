"""Settings of the export: features -> hierarchy of groups -> per-level labels (section ``export``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from h2g_points.config.fields import check_choices
from h2g_points.errors import InputError

# The paper's coarse-to-fine HDBSCAN cluster-selection epsilon schedule (appendix B.2, group recall):
# "0.05 steps from 0.50 to 0.20, 0.025 steps from 0.20 to 0.10, 0.01--0.015 steps from 0.10 to 0.04,
# 0.005 steps from 0.04 to 0.02, and smaller steps down to 0.002". The 0.10..0.04 band is read as 0.01
# steps and the last band as 0.015, 0.01, 0.0075, 0.005, 0.0035, 0.002 (the paper lists no values).
EPS_SCHEDULE = (
    [round(0.50 - 0.05 * i, 4) for i in range(7)]  # 0.50 .. 0.20
    + [round(0.175 - 0.025 * i, 4) for i in range(4)]  # 0.175 .. 0.10
    + [0.09, 0.08, 0.07, 0.06, 0.05, 0.04]
    + [0.035, 0.03, 0.025, 0.02]
    + [0.015, 0.01, 0.0075, 0.005, 0.0035, 0.002]
)

# Coarser steps swept before the paper's schedule. The paper's sweep (for a flat pool of candidate
# groups in one rendered view) starts at 0.50, so every split wider than 0.50 happens in its first
# step and groups separated by 1.0 and by 3.0 land at the same depth of the tree. With tangent norms
# up to loss.max_norm = 4, root groups can be that far apart; these steps give them their own depth.
EPS_COARSE = (4.0, 3.0, 2.0, 1.5, 1.0, 0.75)

DEFAULT_LEVEL_NAMES = ("coarse", "medium", "fine")


def level_names_for(levels: int, names: list[str] | tuple[str, ...] = DEFAULT_LEVEL_NAMES) -> list[str]:
    """``names`` when there are ``levels`` of them, else coarse, medium_1 .. medium_{L-2}, fine."""
    if len(names) == levels:
        return list(names)
    if levels == 1:
        return ["coarse"]
    if levels == 2:
        return ["coarse", "fine"]
    if levels == 3:
        return list(DEFAULT_LEVEL_NAMES)
    return ["coarse"] + [f"medium_{i}" for i in range(1, levels - 1)] + ["fine"]


@dataclass
class ExportConfig:
    levels: int = 3
    """Number of named levels cut through the group tree (level_0 coarsest)."""
    level_names: list[str] = field(default_factory=lambda: list(DEFAULT_LEVEL_NAMES))
    """Names of the levels; when their count differs from 'levels': coarse, medium_1.., fine."""
    level_rule: Literal["supervision", "eps", "depth"] = "supervision"
    """How levels cut the tree: 'supervision' (a group stays whole at level k when the training views'
    2D forests hold its parts together at relative depth k/(L-1), seen through the splats:
    :mod:`h2g_points.export.levels`), 'eps' (by the epsilon or height that made each node, in bands
    separated by the largest jumps in scale) or 'depth' (level k = depth k+1). Without the
    supervision pairs in features.npz (features trained before they were written), 'supervision'
    falls back to 'eps' and says so."""
    level_together: float = 0.5
    """Rule 'supervision': the fraction of a group's pixel pairs (those ``level_scope`` names) that the
    2D forests must hold together at a level for the group to stay whole there (0.3 / 0.5 / 0.7 on
    the synthetic tabletop: docs/METHOD.md)."""
    level_scope: Literal["children", "subtree", "both"] = "both"
    """Rule 'supervision': which pixel pairs of a group decide whether it stays whole: 'children'
    (those across its two children), 'subtree' (those across the children of it or of any group
    below it) or 'both' (the default: the smaller fraction of the two, so a group also comes apart
    when a split below a small peeled-off piece separates what the views keep apart).
    :func:`h2g_points.export.levels.together_scores`; measured in docs/METHOD.md section 4."""
    level_eps: list[float] = field(default_factory=list)
    """Rule 'eps': the lowest epsilon of each level's band, one per level, coarse to fine ([]: automatic)."""
    eps_coarse: list[float] = field(default_factory=lambda: list(EPS_COARSE))
    """Coarser epsilons swept before eps_schedule (set [] for the paper's sweep alone)."""
    eps_schedule: list[float] = field(default_factory=lambda: list(EPS_SCHEDULE))
    """HDBSCAN cluster-selection epsilons, coarse to fine (tangent-space distances; the paper's)."""
    min_cluster_size: int = 30
    min_samples: int = 30
    cluster_selection_method: Literal["leaf", "eom"] = "leaf"
    """HDBSCAN's cluster selection, 'leaf' or 'eom' (the paper names none). With 'leaf' the clusters
    of a node at epsilon are those of its HDBSCAN tree that exist at that distance; 'eom' keeps a
    node whole at every epsilon when the whole is more stable than its parts, which stops the sweep
    early on noisy features (docs/export.md)."""
    allow_single_cluster: bool = True
    """Let HDBSCAN keep a node whole, so that a node splits only at an epsilon below the distance
    between its parts (with false, every node splits at the first epsilon, whatever its scale)."""
    max_nodes: int = 10000
    max_cluster_points: int = 20000
    """HDBSCAN runs on at most this many splats per node (a seeded random subset); the rest join the
    cluster of their nearest clustered splat."""
    pca_dim: int = 32
    """Per node, project the features on their top principal axes before HDBSCAN (0: no PCA)."""
    tree: Literal["linkage", "hdbscan"] = "linkage"
    """How the tree of groups is grown: 'linkage' (average linkage over superpoints, condensed:
    :mod:`h2g_points.export.linkage`) or 'hdbscan' (the recursive HDBSCAN epsilon sweep of the
    paper's group-recall protocol: :mod:`h2g_points.export.hierarchy`)."""
    linkage: Literal["average", "ward"] = "average"
    """Tree 'linkage': how superpoints merge: 'average' (UPGMA: the mean distance of two clusters'
    members) or 'ward' (the merge that adds least to the within-cluster sum of squares, which joins
    small clusters before large ones). Measured on the oracle runs (docs/METHOD.md section 4): Ward's
    part-level nodes are no better and its named levels worse (best group at any level 0.779 / 0.766
    against 0.819 / 0.792, tabletop / cluttered)."""
    superpoints: int = 1500
    """Tree 'linkage': at most this many k-means superpoints are merged by the linkage."""
    min_persistence: float = 1.0
    """Tree 'linkage': a cluster is a group only when the height at which it merges into its parent
    is at least this factor above its core height (:func:`h2g_points.export.linkage.condense`);
    1 keeps every cluster of min_cluster_size splats. Above 1 it drops chance splits of one blob and
    the steps of chains of merges at one scale: 1.5 recovers planted scale levels exactly, but on the
    trained synthetic scenes it dropped real groups (best tree node 0.87 -> 0.75 oracle), so it is
    off by default."""
    features: Literal["lifted", "table"] = "lifted"
    """Which per-splat features are clustered: 'lifted' (read back from the supervised rays each
    splat renders: :mod:`h2g_points.train.lift`) or 'table' (the splat's own trained vector)."""
    min_weight: float = 1.0
    """Splats whose supervised weight (rays' worth of top-K weight over the training views) is below
    this are not clustered; they take the labels of their nearest clustered neighbours in 3D, marked
    as propagated (:mod:`h2g_points.export.propagate`). 0 clusters every splat."""
    render_top_k: int = 8
    """render-levels: contributors per pixel whose weights vote for its label."""
    render_min_alpha: float = 0.5
    """render-levels: pixels whose accumulated alpha is below this get label 0 (none)."""
    overlay_opacity: float = 0.5
    """render-levels: weight of the group colours over the photo in the overlays."""

    def validate(self) -> None:
        check_choices(self, "export")
        if self.levels < 1:
            raise InputError(f"config key 'export.levels': expected >= 1, got {self.levels}")
        if not self.eps_schedule:
            raise InputError("config key 'export.eps_schedule': expected at least one epsilon, got []")
        for name in ("eps_coarse", "eps_schedule"):
            if any(e <= 0 for e in getattr(self, name)):
                raise InputError(
                    f"config key 'export.{name}': every epsilon must be > 0, got {getattr(self, name)}"
                )
        sweep = self.sweep
        if any(b > a for a, b in zip(sweep, sweep[1:])):
            raise InputError(
                f"config keys 'export.eps_coarse' + 'export.eps_schedule': expected coarse to fine (non-increasing), got {sweep}"
            )
        if self.level_eps:
            if len(self.level_eps) != self.levels:
                raise InputError(
                    f"config key 'export.level_eps': expected {self.levels} values (one per level), got {self.level_eps}"
                )
            if any(b > a for a, b in zip(self.level_eps, self.level_eps[1:])) or min(self.level_eps) <= 0:
                raise InputError(
                    f"config key 'export.level_eps': expected positive values, coarse to fine (non-increasing), got {self.level_eps}"
                )
        for name in ("min_cluster_size", "min_samples"):
            if getattr(self, name) < 2:
                raise InputError(f"config key 'export.{name}': expected >= 2, got {getattr(self, name)}")
        if not 2 <= self.max_nodes <= 65535:
            raise InputError(
                f"config key 'export.max_nodes': expected 2..65535 (label maps are uint16), got {self.max_nodes}"
            )
        if self.max_cluster_points < 2 * self.min_cluster_size:
            raise InputError(
                f"config key 'export.max_cluster_points': expected >= 2 * min_cluster_size = {2 * self.min_cluster_size}, got {self.max_cluster_points}"
            )
        if self.pca_dim < 0:
            raise InputError(f"config key 'export.pca_dim': expected >= 0 (0: no PCA), got {self.pca_dim}")
        if not 0.0 <= self.level_together <= 1.0:
            raise InputError(
                f"config key 'export.level_together': expected a value in [0, 1], got {self.level_together}"
            )
        if not self.min_persistence >= 1.0:
            raise InputError(
                f"config key 'export.min_persistence': expected >= 1, got {self.min_persistence}"
            )
        if self.superpoints < 2:
            raise InputError(f"config key 'export.superpoints': expected >= 2, got {self.superpoints}")
        if not self.min_weight >= 0:
            raise InputError(f"config key 'export.min_weight': expected >= 0, got {self.min_weight}")
        if self.render_top_k < 1:
            raise InputError(f"config key 'export.render_top_k': expected >= 1, got {self.render_top_k}")
        if not 0.0 <= self.render_min_alpha <= 1.0:
            raise InputError(
                f"config key 'export.render_min_alpha': expected a value in [0, 1], got {self.render_min_alpha}"
            )
        if not 0.0 <= self.overlay_opacity <= 1.0:
            raise InputError(
                f"config key 'export.overlay_opacity': expected a value in [0, 1], got {self.overlay_opacity}"
            )

    @property
    def sweep(self) -> list[float]:
        """The epsilons swept, coarse to fine: eps_coarse then eps_schedule."""
        return [float(e) for e in (*self.eps_coarse, *self.eps_schedule)]

    @property
    def names(self) -> list[str]:
        return level_names_for(self.levels, self.level_names)
