"""Adatom positions from STM topography: levelling, detection, sub-pixel refinement, forward/backward fusion.

The pipeline for each of a scan's two images is

1. :func:`remove_background` — remove the sample tilt and the per-line z offsets, robustly (bumps masked),
   leaving the bare substrate at ≈ 0 nm;
2. :func:`detect_adatoms` — local maxima of the lightly smoothed image above ``min_height_nm``, at least
   ``min_separation_nm`` apart (OpenCV ``GaussianBlur`` + ``dilate``);
3. :func:`refine_subpixel` — a weighted least-squares fit of a quadratic to ``ln z`` around each peak (an
   anisotropic 2-D Gaussian, solved in closed form); bumps close enough to overlap are then refitted jointly
   as a sum of Gaussians (Levenberg–Marquardt), so that neighbours do not pull each other's centres.

:func:`locate_adatoms` runs this on the forward and the backward image, pairs the detections and averages
each pair, which cancels the tip-lag shift between the two passes (+shift in forward, −shift in backward).

Image conventions are those of :class:`atomlib.instrument.Scan`: ``[row, column]`` arrays of heights in nm,
row 0 at the frame's low-y edge, column 0 at its low-x edge.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from atomlib.instrument import Scan

__all__ = [
    "VisionError",
    "detect_adatoms",
    "locate_adatom",
    "locate_adatoms",
    "refine_subpixel",
    "remove_background",
]

_MIN_SIDE_PX = 4
# Pixels this many noise σ above the robust background, grown by the kernel, are left out of the fit.
_MASK_SIGMA = 3.0
_MASK_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
# Rows with fewer unmasked pixels than this keep their robust (median) offset instead of the masked fit.
_MIN_ROW_PX = 8
_MAD_TO_SIGMA = 1.4826
# Defaults of the detection and fitting steps, shared by the public functions and locate_adatoms.
_SMOOTH_NM = 0.1
_WINDOW_NM = 1.0
_FIT_FRACTION = 0.3
_MAX_ITERATIONS = 30
# Bumps closer than this many σ pull each other's single fits (by ≈ d·exp(−d²/2σ²), < 1 pm beyond 4 σ) and
# are fitted jointly; a joint fit covers every bump out to _FIT_RADIUS_SIGMA σ, the pixels that carry nearly
# all the positional information (the gradient of a Gaussian peaks at 1 σ).
_OVERLAP_SIGMA = 4.0
_FIT_RADIUS_SIGMA = 2.0


class VisionError(ValueError):
    """An image cannot be analysed (wrong shape, empty, non-finite) or holds no adatom where one is needed."""


# -- helpers ---------------------------------------------------------------------------------------------------


def _as_image(image_nm: object, what: str = "image_nm") -> np.ndarray:
    """Validate a topography image at the boundary; return it as a C-contiguous float64 array."""
    try:
        a = np.asarray(image_nm, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise VisionError(f"{what} must be a 2-D array of heights in nm: {exc}") from None
    if a.ndim != 2:
        raise VisionError(f"{what} must be a 2-D array (rows, columns), got {a.ndim}-D with shape {a.shape}")
    if a.size == 0:
        raise VisionError(f"{what} is empty (shape {a.shape})")
    if min(a.shape) < _MIN_SIDE_PX:
        raise VisionError(
            f"{what} must be at least {_MIN_SIDE_PX} × {_MIN_SIDE_PX} pixels, got shape {a.shape}"
        )
    finite = np.isfinite(a)
    if not finite.all():
        n_bad = int(a.size - np.count_nonzero(finite))
        raise VisionError(f"{what} has {n_bad} non-finite pixel(s) (NaN or inf) out of {a.size}")
    return np.ascontiguousarray(a)


def _positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        allowed = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {allowed}, got {value!r}")
    return v


def _median(values: np.ndarray) -> float:
    """Median of a 1-D array (the upper one for even sizes) via partition — several times faster than np.median."""
    k = values.size // 2
    return float(np.partition(values, k)[k])


# -- 1. background ---------------------------------------------------------------------------------------------


def remove_background(image_nm: object) -> np.ndarray:
    """Level a topography image: remove the sample tilt and the per-line offsets, robustly to adatoms.

    The background model is ``z[r, c] = o_r + a · c``: one common slope along the fast (x) axis and a free
    offset per line, which contains both the plane's slope along y and the random line-to-line z offsets.
    A robust start (median pixel difference for the slope, per-line medians for the offsets) locates the
    adatoms; the model is then refitted by least squares on the substrate pixels only, i.e. with every pixel
    more than 3 σ of the pixel noise above the background, and its neighbours, masked.

    Parameters
    ----------
    image_nm : (rows, cols) array_like
        Raw topography, nm, row 0 at low y.

    Returns
    -------
    numpy.ndarray
        ``(rows, cols)`` float64 levelled topography, nm: bare substrate at ≈ 0, adatoms as positive bumps.

    Raises
    ------
    VisionError
        If the image is not 2-D, is empty or smaller than 4 × 4 pixels, or has non-finite pixels.
    """
    return _level(_as_image(image_nm))


def _level(z: np.ndarray) -> np.ndarray:
    """remove_background on a validated float32 or float64 image, computing in that precision."""
    n_rows, n_cols = z.shape
    u = np.arange(n_cols, dtype=z.dtype) - 0.5 * (n_cols - 1)  # centred column index: slope ⟂ offset

    # Robust start. Horizontal differences stay within a line (no line offsets), and a bump's rising and
    # falling flanks are a minority that cancel, so their median is the slope and their spread the pixel
    # noise. Every 4th line (of 128) is plenty for both, and every 2nd pixel for the line medians.
    d = np.diff(z[:: max(1, n_rows // 32)], axis=1).ravel()
    slope = _median(d)
    noise = _MAD_TO_SIGMA * _median(np.abs(d - slope)) / math.sqrt(2.0)  # a difference has √2 · σ
    flat = z - slope * u
    half = flat[:, :: 1 + (n_cols >= 2 * _MIN_ROW_PX)]
    offsets = np.partition(half, half.shape[1] // 2, axis=1)[:, half.shape[1] // 2]  # line medians

    # Mask adatoms: pixels above 3 σ, grown by a few pixels to cover the bumps' faint flanks. Isolated noise
    # pixels above 3 σ (0.1 %) get masked too, which costs a few substrate pixels and biases nothing.
    # The floor keeps a noise-free image from masking its own rounding errors.
    threshold = max(_MASK_SIGMA * noise, 1e-6)
    above = (flat > (offsets + threshold)[:, None]).view(np.uint8)
    substrate = z.dtype.type(1) - cv2.dilate(above, _MASK_KERNEL)
    # Least squares of z = o_r + a·u over substrate pixels, per-line sums by two small matrix products
    # (then in float64: the pooled sums below subtract large, similar numbers).
    powers = np.stack([np.ones_like(u), u, u * u], axis=1)
    n, su, suu = (substrate @ powers).T.astype(np.float64)
    sz, suz = ((substrate * z) @ powers[:, :2]).T.astype(np.float64)
    ok = n >= min(_MIN_ROW_PX, n_cols)
    if ok.any():
        nn = n[ok]
        var = float(np.sum(suu[ok] - su[ok] ** 2 / nn))
        if var > 0:  # pooled within-line regression: the common slope, then each line's offset
            slope = float(np.sum(suz[ok] - su[ok] * sz[ok] / nn) / var)
        flat = z - slope * u
        fitted = (sz - slope * su) / np.maximum(n, 1.0)
        # Lines (almost) covered by adatoms keep a median offset.
        if ok.all():
            offsets = fitted
        else:
            offsets = np.where(ok, fitted, np.partition(flat, n_cols // 2, axis=1)[:, n_cols // 2])
    return flat - offsets.astype(z.dtype)[:, None]


# -- 2. detection ----------------------------------------------------------------------------------------------


def detect_adatoms(
    image_nm: object,
    pixel_nm: float,
    *,
    min_height_nm: float = 0.03,
    min_separation_nm: float = 0.4,
    smooth_nm: float = _SMOOTH_NM,
) -> np.ndarray:
    """Find adatom candidates as local maxima of a levelled image.

    Parameters
    ----------
    image_nm : (rows, cols) array_like
        Levelled topography (see :func:`remove_background`), nm, substrate at ≈ 0.
    pixel_nm : float
        Pixel pitch, nm.
    min_height_nm : float, optional
        Smallest apparent height of an adatom, nm, measured on the smoothed image (smoothing by
        ``smooth_nm`` lowers a 0.8 nm FWHM bump by ≈ 8 %).
    min_separation_nm : float, optional
        Peaks closer than this are one adatom (the higher peak is kept), nm.
    smooth_nm : float, optional
        σ of the Gaussian smoothing applied before the search, nm, which suppresses noise maxima.

    Returns
    -------
    numpy.ndarray
        ``(n, 2)`` int array of peak pixel indices ``(row, column)``, highest peak first; ``(0, 2)`` if none.
    """
    img = _as_image(image_nm)
    return _detect(
        img,
        _positive("pixel_nm", pixel_nm),
        _positive("min_height_nm", min_height_nm),
        _positive("min_separation_nm", min_separation_nm, allow_zero=True),
        _positive("smooth_nm", smooth_nm, allow_zero=True),
    )


def _detect(
    img: np.ndarray, pixel_nm: float, min_height_nm: float, min_separation_nm: float, smooth_nm: float
) -> np.ndarray:
    # float32 is ample for heights (≈ 1e-8 nm resolution at 0.1 nm) and makes OpenCV's filters ~2× faster.
    img32 = img if img.dtype == np.float32 else img.astype(np.float32)
    sigma_px = smooth_nm / pixel_nm
    if sigma_px >= 0.3:
        ksize = 2 * round(3.0 * sigma_px) + 1  # ±3 σ
        blur = cv2.GaussianBlur(img32, (ksize, ksize), sigma_px)
    else:
        blur = img32
    # Candidates: 3 × 3 local maxima above the height threshold (a cheap dilation); the separation rule is
    # applied to these few candidates below (for smooth images the same as a min_separation-wide maximum filter).
    is_peak = (blur >= cv2.dilate(blur, None)) & (blur >= min_height_nm)
    # flatnonzero + divmod: several times faster than a 2-D nonzero.
    rows, cols = np.divmod(np.flatnonzero(is_peak), img.shape[1])
    if rows.size == 0:
        return np.zeros((0, 2), dtype=np.intp)
    order = np.argsort(-blur[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    # Highest first; a candidate closer than min_separation to a kept (higher or equal) peak is part of it.
    keep: list[int] = []
    min_sep2 = (min_separation_nm / pixel_nm) ** 2
    for i in range(rows.size):
        if all((rows[i] - rows[j]) ** 2 + (cols[i] - cols[j]) ** 2 >= min_sep2 for j in keep):
            keep.append(i)
    return np.stack([rows[keep], cols[keep]], axis=1).astype(np.intp)


# -- 3. sub-pixel refinement -----------------------------------------------------------------------------------


def _fit_log_quadratic(
    patch: np.ndarray, gx: np.ndarray, gy: np.ndarray, x_ref: float, y_ref: float, select: np.ndarray
) -> tuple[float, float, float, float] | None:
    """Fit one Gaussian bump in closed form: weighted least squares of a quadratic to ln z on ``select``.

    ``ln z = c0 + c1·u + c2·v + c3·u² + c4·v² + c5·u·v`` (u, v relative to ``x_ref``, ``y_ref``) is exact for
    an anisotropic Gaussian. Weighting the log residuals by z makes the fit equivalent, to first order, to
    least squares on z itself with uniform noise, so that faint pixels do not dominate.

    Returns ``(x, y, height, sigma)`` in nm (``sigma``: the isotropic equivalent), or None if the selection is
    too small or its shape is not a bump (Hessian not negative definite).
    """
    rr, cc = np.divmod(np.flatnonzero(select), select.shape[1])
    if rr.size < 8:
        return None
    vals = patch[rr, cc].astype(np.float64)
    u = gx[cc] - x_ref
    v = gy[rr] - y_ref
    design = np.empty((rr.size, 6))
    design[:, 0] = vals
    design[:, 1] = u * vals
    design[:, 2] = v * vals
    design[:, 3] = u * design[:, 1]
    design[:, 4] = v * design[:, 2]
    design[:, 5] = u * design[:, 2]
    # Normal equations: 6 unknowns, a few hundred pixels — well conditioned in nm units, and much faster
    # than a general lstsq.
    try:
        coef = np.linalg.solve(design.T @ design, design.T @ (vals * np.log(vals)))
    except np.linalg.LinAlgError:  # degenerate selection, e.g. all pixels on one line
        return None
    hxx, hyy, hxy = 2.0 * coef[3], 2.0 * coef[4], coef[5]
    det = hxx * hyy - hxy * hxy
    if not (hxx < 0 and hyy < 0 and det > 0):
        return None
    gxv, gyv = coef[1], coef[2]
    # Centre where the gradient vanishes: H · d0 = −g (2 × 2, by hand).
    dx0 = -(hyy * gxv - hxy * gyv) / det
    dy0 = -(hxx * gyv - hxy * gxv) / det
    log_h = coef[0] + 0.5 * (gxv * dx0 + gyv * dy0)
    # A nearly flat selection gives a tiny curvature and a centre (and height) far off: not a bump.
    span = float(max(np.ptp(u), np.ptp(v), 1e-12))
    if not (math.isfinite(log_h) and log_h < 2.0 and abs(dx0) <= span and abs(dy0) <= span):
        return None
    sigma = math.sqrt(-2.0 / (hxx + hyy))  # H = −I/σ² for an isotropic bump
    return x_ref + dx0, y_ref + dy0, math.exp(log_h), sigma


def _joint_fit(
    img: np.ndarray, xs: np.ndarray, ys: np.ndarray, init: np.ndarray, window_nm: float, max_iterations: int
) -> np.ndarray:
    """Least-squares fit of a sum of isotropic Gaussians to a group of overlapping bumps (Levenberg–Marquardt).

    ``init`` is ``(k, 4)``: x, y, height, sigma (nm) per bump. The fit covers the rectangle that holds every
    bump out to 2 σ (at most ``window_nm``). Returns the fitted ``(k, 4)`` parameters, or ``init`` unchanged
    if the fit runs off to something implausible (a bump leaving its window, a non-positive height or width).

    An isotropic Gaussian is separable, ``h · ey[row] · ex[col]``, and so is every column of the Jacobian
    (the σ derivative is a sum of two separable terms). The normal equations then follow from 1-D dot
    products and a single matrix product with the residual image, instead of from a pixels × parameters
    Jacobian: a few tens of microseconds per iteration.
    """
    k = len(init)
    reach = np.minimum(_FIT_RADIUS_SIGMA * init[:, 3], window_nm)
    c0, c1 = np.searchsorted(xs, [np.min(init[:, 0] - reach), np.max(init[:, 0] + reach)])
    r0, r1 = np.searchsorted(ys, [np.min(init[:, 1] - reach), np.max(init[:, 1] + reach)])
    gx, gy = xs[c0:c1], ys[r0:r1]
    patch = img[r0:r1, c0:c1]
    # Five separable parts per bump (x, y, height, σ via x, σ via y) → its four parameters.
    parts_to_params = np.zeros((4 * k, 5 * k))
    for i in range(k):
        parts_to_params[4 * i + np.array([0, 1, 2, 3, 3]), 5 * i + np.arange(5)] = 1.0

    def evaluate(theta: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        dx = gx[None, :] - theta[:, 0:1]  # (k, cols)
        dy = gy[None, :] - theta[:, 1:2]  # (k, rows)
        inv_s2 = 1.0 / (theta[:, 3:4] * theta[:, 3:4])
        ex = np.exp(-0.5 * inv_s2 * dx * dx)
        ey = np.exp(-0.5 * inv_s2 * dy * dy)
        hy = theta[:, 2:3] * ey
        res = patch - hy.T @ ex
        return res, (dx, dy, inv_s2, ex, ey, hy)

    theta = init.astype(float).copy()
    res, state = evaluate(theta)
    cost = float(np.vdot(res, res))
    lam = 1e-3
    u = np.empty((k, 5, gy.size))
    v = np.empty((k, 5, gx.size))
    for _ in range(max_iterations):
        dx, dy, inv_s2, ex, ey, hy = state
        inv_s = np.sqrt(inv_s2)
        # Row factors u and column factors v of the five parts: x, y, height, σ via x, σ via y.
        u[:, 0] = u[:, 2] = u[:, 3] = ey
        np.multiply(hy * dy, inv_s2, out=u[:, 1])
        np.multiply(u[:, 1] * dy, inv_s, out=u[:, 4])
        v[:, 1] = v[:, 2] = v[:, 4] = ex
        np.multiply(theta[:, 2:3] * ex * dx, inv_s2, out=v[:, 0])
        np.multiply(v[:, 0] * dx, inv_s, out=v[:, 3])
        u2, v2 = u.reshape(5 * k, -1), v.reshape(5 * k, -1)
        # Σ_pixels J_a J_b = (Σ_rows u_a u_b)·(Σ_cols v_a v_b);  Σ_pixels J_a res = u_a · res · v_a.
        jtj = parts_to_params @ ((u2 @ u2.T) * (v2 @ v2.T)) @ parts_to_params.T
        jtr = parts_to_params @ np.einsum("ij,ij->i", u2 @ res, v2)
        diagonal = jtj.diagonal().copy()
        while True:  # Levenberg–Marquardt: damp until the step lowers the cost
            jtj.flat[:: 4 * k + 1] = diagonal * (1.0 + lam)
            try:
                step = np.linalg.solve(jtj, jtr).reshape(k, 4)
            except np.linalg.LinAlgError:  # no pixels constrain some parameter
                return init
            trial = theta + step
            if np.all(trial[:, 2:] > 0):
                t_res, t_state = evaluate(trial)
                t_cost = float(np.vdot(t_res, t_res))
                if t_cost <= cost:
                    break
            lam *= 10.0
            if lam > 1e6:
                return theta if _sane(theta, init, window_nm) else init
        theta, cost, res, state = trial, t_cost, t_res, t_state
        lam = max(lam * 0.1, 1e-7)
        # Near the optimum steps shrink 15–30× per iteration: after one below 5e-3 nm the error is < 5e-4 nm.
        if np.abs(step[:, :2]).max() < 5e-3:
            break
    return theta if _sane(theta, init, window_nm) else init


def _sane(theta: np.ndarray, init: np.ndarray, window_nm: float) -> bool:
    moved = np.hypot(theta[:, 0] - init[:, 0], theta[:, 1] - init[:, 1])
    return bool(np.all(moved <= window_nm) and np.all(theta[:, 2:] > 0))


def _groups(linked: np.ndarray) -> list[list[int]]:
    """Connected components (lists of indices) of a symmetric boolean adjacency matrix; few nodes."""
    label = list(range(len(linked)))
    for i, j in zip(*np.nonzero(linked)):
        a, b = label[i], label[j]
        if a != b:
            label = [a if v == b else v for v in label]
    groups: dict[int, list[int]] = {}
    for i, v in enumerate(label):
        groups.setdefault(v, []).append(i)
    return list(groups.values())


def _refine(
    img: np.ndarray,
    pk: np.ndarray,
    pixel_nm: float,
    window_nm: float,
    fit_fraction: float,
    max_iterations: int,
) -> np.ndarray:
    n_rows, n_cols = img.shape
    xs = (np.arange(n_cols) + 0.5) * pixel_nm
    ys = (np.arange(n_rows) + 0.5) * pixel_nm
    w_px = math.ceil(window_nm / pixel_nm)
    offs_nm = np.arange(-w_px, w_px + 1) * pixel_nm
    disc = offs_nm[:, None] ** 2 + offs_nm[None, :] ** 2 <= window_nm * window_nm  # the window, centred
    # Few peaks: per-peak bookkeeping in plain Python floats is faster than tiny numpy arrays.
    peaks = pk.tolist()
    centres = [((c + 0.5) * pixel_nm, (r + 0.5) * pixel_nm) for r, c in peaks]
    n = len(peaks)
    dist = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            dist[i, j] = dist[j, i] = math.dist(centres[i], centres[j])

    # 1. Closed-form fit of each bump on its own.
    fits = np.empty((n, 4))  # x, y, height, sigma (nm); sigma NaN where the fit failed
    for i, (r, c) in enumerate(peaks):
        r0, r1 = max(r - w_px, 0), min(r + w_px + 1, n_rows)
        c0, c1 = max(c - w_px, 0), min(c + w_px + 1, n_cols)
        gx, gy = xs[c0:c1], ys[r0:r1]
        patch = img[r0:r1, c0:c1]
        x_ref, y_ref = centres[i]
        peak_h = float(img[r, c])
        # The top of the bump (and never a pixel at or below 0, whose log is undefined).
        threshold = max(fit_fraction * peak_h, 1e-9)
        select = disc[r0 - r + w_px : r1 - r + w_px, c0 - c + w_px : c1 - c + w_px] & (patch > threshold)
        for j in range(n):
            if dist[i, j] < 2.0 * window_nm:
                # Give each pixel to its nearest peak (a Voronoi split) so a neighbour's top stays out:
                # |p − c_i| < |p − c_j|  ⇔  2 p·(c_j − c_i) < |c_j|² − |c_i|².
                xj, yj = centres[j]
                bound = xj * xj + yj * yj - x_ref * x_ref - y_ref * y_ref
                select &= (2.0 * (yj - y_ref) * gy)[:, None] + (2.0 * (xj - x_ref) * gx)[None, :] < bound
        fit = _fit_log_quadratic(patch, gx, gy, x_ref, y_ref, select)
        # A centre off the window means the fit extrapolated (e.g. a bump clipped by the frame edge):
        # keep the pixel centre then.
        if fit is None or math.hypot(fit[0] - x_ref, fit[1] - y_ref) > window_nm:
            fits[i] = x_ref, y_ref, max(peak_h, 1e-6), np.nan
        else:
            fits[i] = fit
    if n == 1:
        return fits[:, :2].copy()

    # 2. Bumps that overlap pull each other's single fits (the Voronoi half of a bump plus the neighbour's
    # flank): refit each such group jointly, starting from the single fits.
    sigma = fits[:, 3]
    failed = ~np.isfinite(sigma)
    if failed.any():  # no width from a failed fit: assume the others' typical width
        fits[failed, 3] = float(np.median(sigma[~failed])) if not failed.all() else 0.25 * window_nm
    overlap = dist < _OVERLAP_SIGMA * np.maximum(fits[:, 3][:, None], fits[:, 3][None, :])
    out = fits[:, :2].copy()
    if overlap.any():
        for members in _groups(overlap):
            if len(members) > 1:
                out[members] = _joint_fit(img, xs, ys, fits[members], window_nm, max_iterations)[:, :2]
    return out


def refine_subpixel(
    image_nm: object,
    peaks: object,
    pixel_nm: float,
    *,
    window_nm: float = _WINDOW_NM,
    fit_fraction: float = _FIT_FRACTION,
    max_iterations: int = _MAX_ITERATIONS,
) -> np.ndarray:
    """Sub-pixel adatom positions from peak pixels, by Gaussian fits.

    An isolated peak is fitted in closed form: a weighted least-squares quadratic in ``ln z`` (an anisotropic
    2-D Gaussian) on the pixels within ``window_nm`` whose height exceeds ``fit_fraction`` of the peak's.
    Bumps closer than 4 σ (1.7 FWHM) overlap enough to pull each other's centres — by ≈ 0.1 nm for 1 nm-FWHM
    bumps 1 nm apart — so each group of them is then fitted jointly as a sum of isotropic Gaussians
    (Levenberg–Marquardt, from the closed-form fits made on the pixels nearer to their own peak).

    Parameters
    ----------
    image_nm : (rows, cols) array_like
        Levelled topography (see :func:`remove_background`), nm.
    peaks : (n, 2) array_like of int
        Peak pixel indices ``(row, column)``, e.g. from :func:`detect_adatoms`.
    pixel_nm : float
        Pixel pitch, nm.
    window_nm : float, optional
        Radius of the fitting window around each peak, nm. It should exceed the bump's FWHM.
    fit_fraction : float, optional
        For the closed-form fit, only pixels higher than this fraction of the peak pixel enter (the top of
        the bump, where the signal-to-noise ratio is best and residual background matters least).
    max_iterations : int, optional
        Iteration limit of a joint fit.

    Returns
    -------
    numpy.ndarray
        ``(n, 2)`` float array of ``(x, y)`` positions, nm, measured from the image's low-x, low-y corner
        (pixel ``(r, c)`` has its centre at ``((c + 0.5) · pixel_nm, (r + 0.5) · pixel_nm)``), in the order
        of ``peaks``. A peak whose fit fails (too few pixels, no bump shape) keeps its pixel centre.
    """
    img = _as_image(image_nm)
    pixel_nm = _positive("pixel_nm", pixel_nm)
    window_nm = _positive("window_nm", window_nm)
    if not (0.0 < fit_fraction < 1.0):
        raise ValueError(f"fit_fraction must be in (0, 1), got {fit_fraction!r}")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
    pk = np.asarray(peaks)
    if pk.size == 0:
        return np.zeros((0, 2))
    if pk.ndim != 2 or pk.shape[1] != 2 or not np.issubdtype(pk.dtype, np.integer):
        raise ValueError(f"peaks must be an (n, 2) integer array of (row, column) indices, got {pk!r}")
    n_rows, n_cols = img.shape
    if np.any(pk < 0) or np.any(pk[:, 0] >= n_rows) or np.any(pk[:, 1] >= n_cols):
        raise ValueError(f"peaks must lie inside the {n_rows} × {n_cols} image, got {pk.tolist()}")
    return _refine(img, pk.astype(np.intp), pixel_nm, window_nm, fit_fraction, int(max_iterations))


# -- 4. whole scans --------------------------------------------------------------------------------------------


def _scan_images(scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    fwd = _as_image(scan.forward_nm, "scan.forward_nm")
    bwd = _as_image(scan.backward_nm, "scan.backward_nm")
    expected = (scan.region.pixels, scan.region.pixels)
    for name, img in (("forward_nm", fwd), ("backward_nm", bwd)):
        if img.shape != expected:
            raise VisionError(f"scan.{name} has shape {img.shape}, but its region has {expected} pixels")
    return fwd, bwd


def _positions_in_image(
    image: np.ndarray, origin_nm: np.ndarray, pixel_nm: float, min_height_nm: float, min_separation_nm: float
) -> np.ndarray:
    # The internal steps skip the per-call validation (the scan's images were checked once on entry) and
    # work in float32: ample for heights (≈ 1e-8 nm resolution) and faster on full images.
    levelled = _level(image.astype(np.float32))
    peaks = _detect(levelled, pixel_nm, min_height_nm, min_separation_nm, _SMOOTH_NM)
    if len(peaks) == 0:
        return np.zeros((0, 2))
    return _refine(levelled, peaks, pixel_nm, _WINDOW_NM, _FIT_FRACTION, _MAX_ITERATIONS) + origin_nm


def _match(a: np.ndarray, b: np.ndarray, tol_nm: float) -> list[tuple[int, int]]:
    """Greedy one-to-one pairing of two point sets, closest pairs first, pairs farther than tol_nm dropped."""
    if len(a) == 0 or len(b) == 0:
        return []
    d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    pairs = []
    used_a, used_b = set(), set()
    for flat in np.argsort(d, axis=None, kind="stable"):
        i, j = divmod(int(flat), len(b))
        if d[i, j] > tol_nm:
            break
        if i not in used_a and j not in used_b:
            pairs.append((i, j))
            used_a.add(i)
            used_b.add(j)
    return pairs


def locate_adatoms(
    scan: Scan,
    *,
    min_height_nm: float = 0.03,
    min_separation_nm: float = 0.4,
    match_tolerance_nm: float = 0.2,
    keep_unmatched: bool = False,
) -> np.ndarray:
    """Adatom positions in a scan, from its forward and backward images combined.

    Each image is levelled, searched and refined independently (see the module docstring). Detections are
    paired between the two images (closest first, within ``match_tolerance_nm``) and each pair is averaged,
    which cancels the forward/backward tip-lag shift and halves the noise variance. A detection seen in only
    one image is dropped by default: it is either noise, a tip change during one pass, or an atom at the very
    edge of the frame, and its position would carry the uncancelled shift.

    Parameters
    ----------
    scan : Scan
        The scan (forward and backward images and their region).
    min_height_nm : float, optional
        Smallest apparent adatom height, nm (see :func:`detect_adatoms`).
    min_separation_nm : float, optional
        Closer peaks count as one adatom, nm.
    match_tolerance_nm : float, optional
        Largest distance between a forward and a backward detection of the same adatom, nm.
    keep_unmatched : bool, optional
        Keep detections found in only one of the two images (as they are, unaveraged).

    Returns
    -------
    numpy.ndarray
        ``(n, 2)`` float array of ``(x, y)`` positions in the instrument frame, nm, sorted by x then y;
        ``(0, 2)`` when no adatom is found.

    Raises
    ------
    VisionError
        If an image is not a finite, non-empty 2-D array of the region's shape.
    """
    fwd, bwd = _scan_images(scan)
    min_height_nm = _positive("min_height_nm", min_height_nm)
    min_separation_nm = _positive("min_separation_nm", min_separation_nm, allow_zero=True)
    match_tolerance_nm = _positive("match_tolerance_nm", match_tolerance_nm)
    region = scan.region
    origin = region.origin_nm
    p_f = _positions_in_image(fwd, origin, region.pixel_nm, min_height_nm, min_separation_nm)
    p_b = _positions_in_image(bwd, origin, region.pixel_nm, min_height_nm, min_separation_nm)
    pairs = _match(p_f, p_b, match_tolerance_nm)
    found = [0.5 * (p_f[i] + p_b[j]) for i, j in pairs]
    if keep_unmatched:
        paired_f = {i for i, _ in pairs}
        paired_b = {j for _, j in pairs}
        found += [p for i, p in enumerate(p_f) if i not in paired_f]
        found += [p for j, p in enumerate(p_b) if j not in paired_b]
    if not found:
        return np.zeros((0, 2))
    pos = np.asarray(found, dtype=float)
    return pos[np.lexsort((pos[:, 1], pos[:, 0]))]


def locate_adatom(
    scan: Scan,
    near_nm: object = None,
    *,
    max_distance_nm: float | None = None,
    min_height_nm: float = 0.03,
) -> np.ndarray:
    """The position of the adatom nearest to a point, from a scan.

    Parameters
    ----------
    scan : Scan
        The scan.
    near_nm : (2,) array_like, optional
        Where the adatom is expected, instrument frame, nm; default: the centre of the scan frame.
    max_distance_nm : float, optional
        Refuse adatoms farther than this from ``near_nm``, nm; default: no limit.
    min_height_nm : float, optional
        Smallest apparent adatom height, nm.

    Returns
    -------
    numpy.ndarray
        ``(2,)`` position ``(x, y)`` in the instrument frame, nm.

    Raises
    ------
    VisionError
        If no adatom is found, none lies within ``max_distance_nm``, or the scan's images are invalid.
    """
    ref = np.asarray(scan.region.center_nm if near_nm is None else near_nm, dtype=float)
    if ref.shape != (2,) or not np.all(np.isfinite(ref)):
        raise ValueError(f"near_nm must be a finite (x, y) pair in nm, got {near_nm!r}")
    if max_distance_nm is not None:
        max_distance_nm = _positive("max_distance_nm", max_distance_nm)
    pos = locate_adatoms(scan, min_height_nm=min_height_nm)
    region = scan.region
    if len(pos) == 0:
        raise VisionError(
            f"no adatom found in the {region.size_nm} nm scan at {list(region.center_nm)} nm "
            f"(no bump higher than {min_height_nm} nm in both forward and backward images)"
        )
    d = np.hypot(*(pos - ref).T)
    best = int(np.argmin(d))
    if max_distance_nm is not None and d[best] > max_distance_nm:
        raise VisionError(
            f"no adatom within {max_distance_nm} nm of {ref.tolist()} nm: the nearest of {len(pos)} found is "
            f"{d[best]:.3f} nm away, at {pos[best].round(3).tolist()} nm"
        )
    return pos[best].copy()
