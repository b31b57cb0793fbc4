"""The OpenMP runtime's spin bounds, set in the environment when ``h2g_points`` is imported: before
torch loads the runtime, which reads them once (see :mod:`h2g_points.utils.threads`). A module of its
own so that the package's first import stays light."""

from __future__ import annotations

import os

# how long an idle OpenMP thread spins before it sleeps: ~1000 pause instructions (GNU, tens of
# microseconds; the default 300000 is milliseconds on recent cores), 1 ms (LLVM; default 200 ms)
OPENMP_DEFAULTS = {"GOMP_SPINCOUNT": "1000", "KMP_BLOCKTIME": "1"}


def set_openmp_defaults() -> None:
    """Set :data:`OPENMP_DEFAULTS` unless the user chose a wait policy (``OMP_WAIT_POLICY``) or the
    variables themselves. Effective only before the runtime is loaded; child processes inherit them."""
    if "OMP_WAIT_POLICY" in os.environ:
        return
    for key, value in OPENMP_DEFAULTS.items():
        os.environ.setdefault(key, value)
