"""2D hierarchy supervision (paper Sec. 3.1): proposals -> leaves -> descriptors -> trees, per image.

    from h2g_points.supervision import supervise_scene, load_supervision
    paths = supervise_scene("data/tumbler", "work/tumbler", load_config())
    sup = load_supervision(paths[0])   # sup.leaf_labels [H,W], sup.parents, sup.roots, sup.depths

Trees alone: :func:`spectral_tree`, :func:`sparsest_cut_tree`, :func:`dasgupta_cost`
(:mod:`h2g_points.supervision.tree`). Names are imported on first use (:mod:`h2g_points.utils.lazy`), as in every stage package.
"""

from h2g_points.utils.lazy import lazy_exports

_EXPORTS = {
    "ImageSupervision": "h2g_points.supervision.format",
    "load_supervision": "h2g_points.supervision.format",
    "supervise_image": "h2g_points.supervision.build",
    "supervise_scene": "h2g_points.supervision.pipeline",
    "build_forest": "h2g_points.supervision.build",
    "Tree": "h2g_points.supervision.tree",
    "spectral_tree": "h2g_points.supervision.tree",
    "sparsest_cut_tree": "h2g_points.supervision.tree",
    "dasgupta_cost": "h2g_points.supervision.tree",
    "ProposalSet": "h2g_points.supervision.leaves",
    "LeafSet": "h2g_points.supervision.leaves",
    "build_leaves": "h2g_points.supervision.leaves",
    "image_proposals": "h2g_points.supervision.proposals",
    "leaf_descriptors": "h2g_points.supervision.descriptors",
    "SupervisionConfig": "h2g_points.config.supervision",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
