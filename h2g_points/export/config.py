"""Settings of the export: features -> hierarchy of groups -> per-level labels (section ``export``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from h2g_points.errors import InputError

# The paper's coarse-to-fine HDBSCAN cluster-selection epsilon schedule (appendix B.2)
EPS_SCHEDULE = (
    [round(0.50 - 0.05 * i, 4) for i in range(7)]  # 0.50 .. 0.20
    + [round(0.175 - 0.025 * i, 4) for i in range(4)]  # 0.175 .. 0.10
    + [0.09, 0.08, 0.07, 0.06, 0.05, 0.04]
    + [0.035, 0.03, 0.025, 0.02]
    + [0.015, 0.01, 0.0075, 0.005, 0.0035, 0.002]
)


@dataclass
class ExportConfig:
    levels: int = 3
    """Number of named levels cut through the group tree (level_0 coarsest)."""
    level_names: list[str] = field(default_factory=lambda: ["coarse", "medium", "fine"])
    eps_schedule: list[float] = field(default_factory=lambda: list(EPS_SCHEDULE))
    min_cluster_size: int = 30
    min_samples: int = 30
    max_nodes: int = 10000
    max_cluster_points: int = 20000
    """HDBSCAN runs on at most this many splats per node (a random subset); the rest join the nearest cluster."""

    def validate(self) -> None:
        if self.levels < 1:
            raise InputError(f"config key 'export.levels': expected >= 1, got {self.levels}")
        if any(e <= 0 for e in self.eps_schedule):
            raise InputError("config key 'export.eps_schedule': every epsilon must be > 0")
