"""Rasterisation constants shared by the torch reference and the C++ core.

The C++ core defines the same numbers in ``csrc/rasterize.h``; ``_core.constants()`` returns them and a
test checks that both agree.
"""

TILE = 16  # tile side in pixels
EPS2D = 0.3  # EWA low-pass: added to the diagonal of every 2D covariance (px^2)
EXTENT_SIGMA = 3.0  # a splat's footprint is the bounding box of its 3-sigma ellipse
ALPHA_MAX = 0.99  # alpha = min(ALPHA_MAX, opacity * exp(-sigma))
ALPHA_MIN = 1.0 / 255.0  # contributions with alpha below this are skipped
T_MIN = 1e-4  # a pixel stops before the splat that would bring its transmittance to T_MIN or below
DEPTH_ALPHA_FLOOR = 1e-10  # expected depth = sum(w z) / max(alpha, DEPTH_ALPHA_FLOOR)
