"""The root :class:`Config`: one section per pipeline stage, each a dataclass of its own module."""

from __future__ import annotations

from dataclasses import dataclass, field

from h2g_points.config.eval import EvalConfig
from h2g_points.config.export import ExportConfig
from h2g_points.config.scene import SceneConfig
from h2g_points.config.supervision import SupervisionConfig
from h2g_points.config.train import ColourConfig, GroupingConfig, LossConfig


@dataclass
class Config:
    """The whole pipeline's settings."""

    seed: int = 0
    """Seed of every random choice (ray sampling, initialisation, damage of oracle proposals)."""
    num_threads: int = 0
    """Threads for torch and the C++ cores; 0: as many as other processes leave cores free (all on an
    idle machine), re-checked at every stage and every few seconds of training; N fixes the count
    (and so the rounding of parallel sums: runs repeat bit for bit)."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    colour: ColourConfig = field(default_factory=ColourConfig)
    grouping: GroupingConfig = field(default_factory=GroupingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
