"""h2g_points: hierarchy-aware hyperbolic grouping of Gaussian splat clouds on the CPU.

The package imports without its optional extras (``viewer``: open3d, ``models``: transformers);
features that need them raise one clear error naming the extra to install.
"""

from h2g_points._openmp import set_openmp_defaults

set_openmp_defaults()  # before anything loads torch and its OpenMP runtime (h2g_points.utils.threads)

from importlib.metadata import PackageNotFoundError, version  # noqa: E402

try:
    __version__ = version("h2g-points")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

from h2g_points.errors import InputError  # noqa: E402

__all__ = ["InputError", "__version__"]
