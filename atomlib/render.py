"""A scan as an RGB picture with the adatom and the target drawn: the env's ``render()``, a live view's frame.

Pure numpy: takes an image and its frame geometry, returns an ``(H, W, 3)`` uint8 array with +y up (row 0 at
the frame's high-y edge, as a screen or a video shows it).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ADATOM_RGB", "TARGET_RGB", "height_rgb", "scan_frame_rgb"]

ADATOM_RGB = (0, 255, 255)
"""Colour of the adatom's cross (cyan)."""
TARGET_RGB = (0, 255, 0)
"""Colour of the target's dot and success circle (green)."""
_CROSS_HALF_NM = 0.25
_LINE_PX = 0.6  # half-width of drawn lines, screen pixels


def height_rgb(image_nm: np.ndarray) -> np.ndarray:
    """Apparent heights as ``afmhot``-like RGB uint8 colours, scaled between the 1st and 99.5th percentiles.

    A flat or empty (all non-finite) image is black; non-finite pixels are black.
    """
    img = np.asarray(image_nm, dtype=float)
    finite = np.isfinite(img)
    t = np.zeros(img.shape)
    if finite.any():
        lo, hi = np.percentile(img[finite], [1.0, 99.5])
        if hi > lo:
            t = np.where(finite, np.clip((img - lo) / (hi - lo), 0.0, 1.0), 0.0)
    rgb = np.stack([np.clip(2 * t, 0, 1), np.clip(2 * t - 0.5, 0, 1), np.clip(2 * t - 1, 0, 1)], axis=-1)
    return np.round(rgb * 255).astype(np.uint8)


def scan_frame_rgb(image_nm: np.ndarray | None, origin_nm, size_nm: float, pixels: int, *, adatom_nm=None,
                   target_nm=None, threshold_nm: float | None = None, upscale: int = 1) -> np.ndarray:
    """One frame: the scan ``image_nm`` with a cross on ``adatom_nm`` and a dot (plus a circle of radius
    ``threshold_nm``) on ``target_nm``.

    Parameters
    ----------
    image_nm : ``(pixels, pixels)`` apparent heights, nm, row 0 at the frame's low-y edge (a
        :class:`~atomlib.instrument.Scan` image); None for a black background.
    origin_nm : lower-left corner (x, y) of the frame, nm.
    size_nm : edge length of the square frame, nm.
    pixels : pixels per line of the scan.
    adatom_nm, target_nm : (x, y) positions in the same frame, nm; None (or outside the frame): not drawn.
    threshold_nm : radius of the success circle around the target, nm; None: no circle.
    upscale : screen pixels per scan pixel along each axis (nearest-neighbour).

    Returns
    -------
    ``(pixels·upscale, pixels·upscale, 3)`` uint8 array, +y up.
    """
    if int(pixels) != pixels or pixels < 1:
        raise ValueError(f"pixels must be a positive integer, got {pixels!r}")
    if int(upscale) != upscale or upscale < 1:
        raise ValueError(f"upscale must be a positive integer, got {upscale!r}")
    if not (np.isfinite(size_nm) and size_nm > 0):
        raise ValueError(f"size_nm must be > 0, got {size_nm!r}")
    pixels, upscale = int(pixels), int(upscale)
    if image_nm is None:
        rgb = np.zeros((pixels, pixels, 3), dtype=np.uint8)
    else:
        if np.shape(image_nm) != (pixels, pixels):
            raise ValueError(f"image_nm must have shape ({pixels}, {pixels}), got {np.shape(image_nm)}")
        rgb = height_rgb(image_nm)
    rgb = np.repeat(np.repeat(rgb, upscale, axis=0), upscale, axis=1)
    n = pixels * upscale
    px_nm = size_nm / n
    x0, y0 = (float(v) for v in np.asarray(origin_nm, dtype=float).reshape(2))
    xs = x0 + (np.arange(n) + 0.5) * px_nm
    ys = y0 + (np.arange(n) + 0.5) * px_nm
    line_nm = _LINE_PX * max(px_nm, size_nm / 256)  # lines at least ~1 px of a 256-px view wide
    if target_nm is not None:
        dx, dy = xs[None, :] - float(target_nm[0]), ys[:, None] - float(target_nm[1])
        d = np.hypot(dx, dy)
        mask = d <= 2 * line_nm
        if threshold_nm is not None:
            mask |= np.abs(d - float(threshold_nm)) <= line_nm
        rgb[mask] = TARGET_RGB
    if adatom_nm is not None:
        dx, dy = np.abs(xs[None, :] - float(adatom_nm[0])), np.abs(ys[:, None] - float(adatom_nm[1]))
        mask = ((dx <= line_nm) & (dy <= _CROSS_HALF_NM)) | ((dy <= line_nm) & (dx <= _CROSS_HALF_NM))
        rgb[mask] = ADATOM_RGB
    return np.ascontiguousarray(rgb[::-1])
