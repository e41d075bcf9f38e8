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
:func:`resolve_pairs` then completes a detection list from the image residual (pairs closer than the bump
width, which image as one bump), given the single-adatom bump shape from :func:`blob_reference`. The fits
themselves are in :mod:`atomlib.subpixel`.

Image conventions are those of :class:`atomlib.instrument.Scan`: ``[row, column]`` arrays of heights in nm,
row 0 at the frame's low-y edge, column 0 at its low-x edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from atomlib.instrument import Scan
from atomlib.subpixel import fit_bounded, refine_peaks, render_gaussians

__all__ = [
    "BlobReference",
    "VisionError",
    "blob_reference",
    "detect_adatoms",
    "locate_adatom",
    "locate_adatoms",
    "refine_subpixel",
    "remove_background",
    "resolve_pairs",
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
    return refine_peaks(img, pk.astype(np.intp), pixel_nm, window_nm, fit_fraction, int(max_iterations))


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
    return refine_peaks(levelled, peaks, pixel_nm, _WINDOW_NM, _FIT_FRACTION, _MAX_ITERATIONS) + origin_nm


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


# -- 5. unresolved pairs --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BlobReference:
    """Apparent height and width of a single adatom in this microscope's scans (from isolated adatoms)."""

    height_nm: float
    sigma_nm: float


def _window(img: np.ndarray, xs: np.ndarray, ys: np.ndarray, c: np.ndarray, r: float):
    c0, c1 = np.searchsorted(xs, [c[0] - r, c[0] + r])
    r0, r1 = np.searchsorted(ys, [c[1] - r, c[1] + r])
    return img[r0:r1, c0:c1], xs[c0:c1], ys[r0:r1]


def _levelled(scan) -> np.ndarray:
    return 0.5 * (remove_background(scan.forward_nm) + remove_background(scan.backward_nm))


def blob_reference(scan, positions_nm: np.ndarray) -> BlobReference | None:
    """Height and width of single adatoms: the median single-Gaussian fit over isolated detections (none
    within 2 nm), which are single adatoms in all but rare cases. None with fewer than 3 isolated ones."""
    p = np.asarray(positions_nm, dtype=float).reshape(-1, 2)
    if len(p) < 3:
        return None
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    d[np.diag_indices(len(p))] = np.inf
    iso = np.flatnonzero(d.min(axis=1) > 2.0)[:12]
    if len(iso) < 3:
        return None
    img = _levelled(scan)
    xs, ys = scan.region.pixel_centers_nm()
    hs, ss = [], []
    for i in iso:
        w, gx, gy = _window(img, xs, ys, p[i], 0.9)
        if w.size < 50:
            continue
        fit, _ = fit_bounded(w, gx, gy, np.array([[p[i][0], p[i][1], float(w.max())]]), None)
        hs.append(fit[0, 2])
        ss.append(fit[1, 0])
    if len(hs) < 3:
        return None
    return BlobReference(float(np.median(hs)), float(np.median(ss)))


def resolve_pairs(scan, positions_nm: np.ndarray, ref: BlobReference, *, threshold: float = 0.3,
                  max_added: int = 40, edge_nm: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Complete a scan's adatom list from the image residual: split unresolved pairs, find missed adatoms.

    Two adatoms closer than about the bump width (0.7–1 nm, tip dependent) image as one bump and vision reports
    one adatom at their midpoint (or none); a path planned past that point can hit the hidden partner. Here the
    image is modelled as single-adatom bumps (height and width from :func:`blob_reference`) at the detections;
    wherever the residual (image − model) rises above ``threshold`` × the bump height, an adatom is added there
    and the adatoms within 1 nm of it are refitted jointly (positions and heights, the width fixed), until no
    such residual is left. Fitted pairs closer than 0.3 nm (a dimer, one bump of twice the height) are returned
    as clusters.

    Returns
    -------
    atoms_nm : ``(k, 2)`` adatom positions (instrument frame), nm.
    clusters_nm : ``(c, 2)`` positions of bumps that hold more than one adatom but could not be split, nm.
    """
    p = np.asarray(positions_nm, dtype=float).reshape(-1, 2)
    img = _levelled(scan)
    xs, ys = scan.region.pixel_centers_nm()
    s0, h0 = ref.sigma_nm, ref.height_nm
    atoms = [q for q in p]
    heights = [h0] * len(atoms)
    resid = img - render_gaussians(xs, ys, np.asarray(atoms).reshape(-1, 2), np.asarray(heights), s0)
    e = math.ceil(edge_nm / scan.region.pixel_nm)
    interior = np.zeros_like(resid, dtype=bool)
    interior[e:-e or None, e:-e or None] = True
    def refit(group: list[int], extra: np.ndarray | None) -> None:
        """Jointly refit the adatoms ``group`` (and a new one at ``extra``) against the image, others fixed."""
        arr = np.asarray(atoms).reshape(-1, 2)
        init = [[*arr[i], heights[i]] for i in group]
        if extra is not None:
            init.append([extra[0], extra[1], h0])
        init = np.asarray(init)
        lo = init[:, :2].min(axis=0) - 2.5 * s0
        hi = init[:, :2].max(axis=0) + 2.5 * s0
        c0, c1 = np.searchsorted(xs, [lo[0], hi[0]])
        r0, r1 = np.searchsorted(ys, [lo[1], hi[1]])
        gx, gy = xs[c0:c1], ys[r0:r1]
        rest = [i for i in range(len(arr)) if i not in group]
        w = img[r0:r1, c0:c1] - render_gaussians(gx, gy, arr[rest].reshape(-1, 2), np.asarray(heights)[rest], s0)
        # Heights bounded near a single adatom's: a bump that needs more is more than one adatom, and the
        # residual then calls for another one.
        init[:, 2] = np.clip(init[:, 2], 0.5 * h0, 1.25 * h0)
        fit, _ = fit_bounded(w, gx, gy, init, s0, bounds_h=(0.5 * h0, 1.25 * h0))
        for k, i in enumerate(group):
            atoms[i] = fit[k, :2]
            heights[i] = fit[k, 2]
        if extra is not None:
            atoms.append(fit[-1, :2])
            heights.append(fit[-1, 2])
        # Refresh the residual where the group's bumps changed.
        arr = np.asarray(atoms).reshape(-1, 2)
        lo2 = np.minimum(lo, fit[:, :2].min(axis=0)) - 2.0 * s0
        hi2 = np.maximum(hi, fit[:, :2].max(axis=0)) + 2.0 * s0
        c0, c1 = np.searchsorted(xs, [lo2[0], hi2[0]])
        r0, r1 = np.searchsorted(ys, [lo2[1], hi2[1]])
        resid[r0:r1, c0:c1] = img[r0:r1, c0:c1] - render_gaussians(xs[c0:c1], ys[r0:r1], arr, np.asarray(heights), s0)

    def add_from_residual(budget: int) -> None:
        for _ in range(budget):
            masked = np.where(interior, resid, -np.inf)
            r, c = np.unravel_index(int(np.argmax(masked)), masked.shape)
            if masked[r, c] <= threshold * h0:
                return
            new = np.array([xs[c], ys[r]])
            arr = np.asarray(atoms).reshape(-1, 2)
            group = [i for i in range(len(arr)) if np.linalg.norm(arr[i] - new) < 1.0]
            refit(group, new)

    touched = len(atoms)
    add_from_residual(int(max_added))
    if len(atoms) > touched:
        # Polish: refit every close group (adatoms within 1.2 nm of each other, chained) that holds an addition.
        arr = np.asarray(atoms).reshape(-1, 2)
        dd = np.linalg.norm(arr[:, None] - arr[None], axis=2)
        seen = np.zeros(len(arr), dtype=bool)
        for i in range(touched, len(arr)):
            if seen[i]:
                continue
            comp, stack = [], [i]
            while stack:
                j = stack.pop()
                if seen[j]:
                    continue
                seen[j] = True
                comp.append(j)
                stack.extend(np.flatnonzero((dd[j] < 1.2) & ~seen).tolist())
            if len(comp) > 1:
                refit(sorted(comp), None)
        add_from_residual(max(1, int(max_added) // 4))
    arr = np.asarray(atoms).reshape(-1, 2)
    h = np.asarray(heights)
    keep = h >= 0.4 * h0  # a fitted bump much fainter than an adatom is noise or an edge artefact
    arr, h = arr[keep], h[keep]
    # Fitted centres closer than 0.3 nm: a dimer or cluster, not two movable adatoms.
    out, clusters, used = [], [], np.zeros(len(arr), dtype=bool)
    for i in range(len(arr)):
        if used[i]:
            continue
        close = np.flatnonzero((np.linalg.norm(arr - arr[i], axis=1) < 0.3) & ~used)
        used[close] = True
        if len(close) > 1 or h[i] > 1.6 * h0:
            clusters.append(arr[close].mean(axis=0))
        else:
            out.append(arr[i])
    return np.asarray(out).reshape(-1, 2), np.asarray(clusters).reshape(-1, 2)
