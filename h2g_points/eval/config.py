"""Settings of the evaluation protocols (section ``eval``; paper appendix B)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class EvalConfig:
    thresholds: int = 1000
    """3D Completeness: thresholds swept linearly in [0, max_threshold]."""
    max_threshold: float = 0.99
    budgets: list[int] = field(default_factory=lambda: [50, 100, 150, 180, 300, 500, 750, 1000, 1500, 2000])
    budget_seeds: int = 100
    min_size: int = 30
    """Group recall: HDBSCAN min_samples / min_cluster_size and the smallest kept candidate."""
    max_candidates: int = 10000
