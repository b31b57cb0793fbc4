"""The root :class:`Config`: one section per pipeline stage, each a dataclass of its own module."""

from __future__ import annotations

from dataclasses import dataclass, field

from h2g_points.config.eval import EvalConfig
from h2g_points.config.export import ExportConfig
from h2g_points.config.scene import SceneConfig
from h2g_points.config.supervision import SupervisionConfig
from h2g_points.config.train import ColourConfig, GroupingConfig, LossConfig
from h2g_points.errors import InputError

MAX_SEED = 2**31 - 1


@dataclass
class Config:
    """The whole pipeline's settings."""

    seed: int = 0
    """Seed of every random choice (ray sampling, initialisation, damage of oracle proposals);
    0 .. 2**31 - 1 (the stages derive further seeds from it, and every generator takes those)."""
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

    def validate(self) -> None:
        if not 0 <= self.seed <= MAX_SEED:
            raise InputError(f"config key 'seed': expected an integer in 0..{MAX_SEED}, got {self.seed}")
        if not 0 <= self.num_threads <= 4096:
            raise InputError(
                f"config key 'num_threads': expected 0 (the library default) or a number of threads, "
                f"got {self.num_threads}"
            )
