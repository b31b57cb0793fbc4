"""The explicit scene representation: a cloud of 3D Gaussian splats.

Activated values are stored (scales > 0, opacities in (0, 1), colours in [0, 1]); optimisers work on
their own unconstrained parameters (log scales, logit opacities) and convert with :meth:`Splats.from_raw`.

    means: [N, 3] world, quats: [N, 4] (w, x, y, z), scales: [N, 3], opacities: [N], colors: [N, 3]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from h2g_points.errors import InputError

_FIELDS = ("means", "quats", "scales", "opacities", "colors")


@dataclass
class Splats:
    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4] (w, x, y, z)
    scales: torch.Tensor  # [N, 3] > 0
    opacities: torch.Tensor  # [N] in (0, 1)
    colors: torch.Tensor  # [N, 3] in [0, 1]

    def __post_init__(self):
        n = self.means.shape[0]
        expect = {"means": (n, 3), "quats": (n, 4), "scales": (n, 3), "opacities": (n,), "colors": (n, 3)}
        for name, shape in expect.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise InputError(f"Splats.{name}: expected shape {list(shape)}, got {list(t.shape)}")

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def to(self, dtype: torch.dtype | None = None) -> Splats:
        return Splats(*(getattr(self, f).to(dtype=dtype) for f in _FIELDS))

    def detach(self) -> Splats:
        return Splats(*(getattr(self, f).detach() for f in _FIELDS))

    def subset(self, index) -> Splats:
        return Splats(*(getattr(self, f)[index] for f in _FIELDS))

    @staticmethod
    def from_raw(means, quats, log_scales, logit_opacities, colors) -> Splats:
        return Splats(means, quats, torch.exp(log_scales), torch.sigmoid(logit_opacities), colors)

    def finite_mask(self) -> torch.Tensor:
        ok = torch.ones(len(self), dtype=torch.bool)
        for f in _FIELDS:
            t = getattr(self, f)
            ok &= torch.isfinite(t.reshape(len(self), -1)).all(dim=1)
        return ok

    def digest(self) -> str:
        """A short content hash of the five arrays (float32, as saved): the id of these splats that
        later stages record (features trained on them, exports made from them)."""
        from h2g_points.utils.io import array_digest

        return array_digest(*(getattr(self, f).detach().cpu().numpy().astype(np.float32) for f in _FIELDS))

    def save(self, path: str | os.PathLike, **extra: np.ndarray) -> Path:
        from h2g_points.utils.io import atomic_savez

        arrays = {f: getattr(self, f).detach().cpu().numpy().astype(np.float32) for f in _FIELDS}
        return atomic_savez(path, **arrays, **extra)

    @staticmethod
    def load(path: str | os.PathLike, dtype: torch.dtype = torch.float32) -> Splats:
        path = Path(path)
        if not path.exists():
            raise InputError(f"{path}: no such splat file")
        try:
            with open(path, "rb") as f, np.load(f) as data:
                missing = [f for f in _FIELDS if f not in data.files]
                if missing:
                    raise InputError(f"{path}: not a splat file, missing arrays {', '.join(missing)}")
                arrays = {f: torch.from_numpy(np.asarray(data[f])).to(dtype) for f in _FIELDS}
        except InputError:
            raise
        except Exception as exc:  # zipfile/pickle errors of a damaged file
            raise InputError(f"{path}: cannot read splat file ({type(exc).__name__}: {exc})") from None
        return Splats(**arrays)
