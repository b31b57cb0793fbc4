"""Scenes: COLMAP scene folders in (:func:`load_scene`), photos to COLMAP (:mod:`h2g_points.scene.sfm`),
splat initialisation from the sparse points (:func:`init_splats`), synthetic scenes with ground truth
(:mod:`h2g_points.scene.synth`).

    scene = load_scene("data/tumbler", cfg.scene)
    scene.views[0].K, scene.views[0].cam_from_world, scene.views[0].image
    splats = init_splats(scene, cfg.scene, seed=0)

The names are imported on first use (:mod:`h2g_points.utils.lazy`), as in every stage package.
"""

from h2g_points.utils.lazy import lazy_exports

_EXPORTS = {
    "Scene": "h2g_points.scene.colmap",
    "SparsePoints": "h2g_points.scene.colmap",
    "View": "h2g_points.scene.colmap",
    "load_scene": "h2g_points.scene.colmap",
    "read_model": "h2g_points.scene.colmap",
    "SceneConfig": "h2g_points.config.scene",
    "init_splats": "h2g_points.scene.init",
    "reconstruct": "h2g_points.scene.sfm",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
