"""Rotations of 3D space from unit quaternions (w, x, y, z), the splats' orientation convention."""

from __future__ import annotations

import torch

__all__ = ["quat_to_rotmat"]


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """quats [N, 4] (w, x, y, z), any norm > 0 -> rotation matrices [N, 3, 3]."""
    q = quats / torch.linalg.vector_norm(quats, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(-1, 3, 3)
