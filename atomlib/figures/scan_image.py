"""A scan as an image: the levelled forward topograph in pm with its extent in nm (Fig. 1c, 3c, S7, S9)."""

from __future__ import annotations

import numpy as np

from atomlib.vision import remove_background


def scan_image_pm(scan, shift_nm=(0.0, 0.0)) -> tuple[np.ndarray, list[float]]:
    """A scan's levelled forward image in pm and its imshow extent in nm, shifted by ``-shift_nm``."""
    sx, sy = (float(v) for v in shift_nm)
    x0, y0 = scan.region.origin_nm
    s = scan.region.size_nm
    return 1000 * remove_background(scan.forward_nm), [x0 - sx, x0 - sx + s, y0 - sy, y0 - sy + s]
