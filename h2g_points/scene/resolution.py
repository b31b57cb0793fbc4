"""The working resolution (``scene.work_side``): the view size at which supervision and the two
training stages work, chosen from the photo size, while export renders and evaluation keep the views'
own size (``scene.max_side``, ``scene.downscale``).

Large photos cost the pixel-level stages in proportion to their pixels: a 1440x1920 phone photo has
5.8x the pixels of the tumbler's 800x600 (colour stage at ``image_scale`` 0.5: 720x960 against
400x300), and the supervision, the ray pools and the lifted features render every view at its size.
The splats are 3-D, so every later stage can render at any size; only the supervision's label maps
and the grouping stage's rays must share one size, which this module gives them both.
"""

from __future__ import annotations

import dataclasses
import os

from h2g_points.config.scene import SceneConfig

_NOTED: set[str] = set()


def working_config(cfg: SceneConfig | None) -> SceneConfig:
    """``cfg`` with ``max_side`` capped at ``work_side`` (unchanged when ``work_side`` is 0)."""
    cfg = cfg if cfg is not None else SceneConfig()
    if not cfg.work_side:
        return cfg
    side = min(cfg.max_side, cfg.work_side) if cfg.max_side else cfg.work_side
    return dataclasses.replace(cfg, max_side=side)


def _sizes(views) -> str:
    sizes = sorted({(v.width, v.height) for v in views})
    text = ", ".join(f"{w}x{h}" for w, h in sizes[:3])
    return text + (f" and {len(sizes) - 3} more sizes" if len(sizes) > 3 else "")


def load_working_scene(
    scene_dir: str | os.PathLike, cfg: SceneConfig | None, image_scale: float | None = None
):
    """The scene at the working resolution (:func:`working_config`), and one note on stderr when that
    resizes its views: their size, the working size, the colour stage's size (``image_scale`` of the
    working size, when given) and the size that export renders keep."""
    from h2g_points.scene import load_scene
    from h2g_points.scene.undistort import target_size
    from h2g_points.utils.log import note

    cfg = cfg if cfg is not None else SceneConfig()
    scene = load_scene(scene_dir, working_config(cfg))
    full = [
        target_size(*v.camera.undistorted_size, downscale=cfg.downscale, max_side=cfg.max_side)
        for v in scene.views
    ]
    if any(f != (v.width, v.height) for f, v in zip(full, scene.views)):
        from types import SimpleNamespace

        originals = [SimpleNamespace(width=w, height=h) for w, h in full]
        colour = ""
        if image_scale is not None:
            scaled = [
                SimpleNamespace(
                    width=max(1, round(v.width * image_scale)), height=max(1, round(v.height * image_scale))
                )
                for v in scene.views
            ]
            colour = f", the colour stage at {_sizes(scaled)} (colour.image_scale={image_scale:g})"
        message = (
            f"views {_sizes(originals)}: supervision and training work at {_sizes(scene.views)} "
            f"(scene.work_side={cfg.work_side}){colour}; export renders keep {_sizes(originals)}"
        )
        if message not in _NOTED:  # once per process (``run`` loads the scene for several stages)
            _NOTED.add(message)
            note(message)
    return scene
