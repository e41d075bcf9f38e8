"""Scan rendering for the simulated STM: forward and backward constant-current topography of adatoms.

Each adatom is a Gaussian bump of apparent height ``bump_height_nm`` and width ``fwhm_nm`` on a tilted,
slightly corrugated substrate, with white pixel noise, random per-line offsets, a small forward/backward
lateral shift (tip lag / piezo hysteresis) and constant sample drift during the frame. Overlapping bumps add.

Conventions follow :class:`atomlib.instrument.Scan`: images are ``(pixels, pixels)``, indexed
``[row, column]``, row 0 at the frame's low-y edge, column 0 at its low-x edge, and the backward image is not
mirrored. Row ``r`` is recorded at ``(r + 0.5) / pixels * scan_time_s`` after the start of the frame (the
forward and backward passes of a line are taken back to back, so they share that time).

All randomness comes from the ``rng`` passed in, so the same generator state gives identical images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri

from atomlib.instrument import ScanRegion

__all__ = ["ImagingParams", "render_scan", "scan_mid_positions_nm"]

# Bumps are evaluated only within this many σ of their centre: the tail beyond is < 4e-4 of the height
# (≈ 0.03 pm for a 0.1 nm bump), far below the pixel noise.
_CUTOFF_SIGMA = 4.0
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


# Unit normal deviates by inverse-CDF lookup of uniform 16-bit integers: 65 536 equiprobable levels (rms
# 1 − 1e-5, tails cut at 4.3 σ), indistinguishable from Gaussian pixel noise and ~4× faster than
# Generator.standard_normal, which alone would take most of a frame's rendering budget.
_NORMAL_LEVELS = ndtri((np.arange(2**16) + 0.5) / 2**16)


def _unit_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Approximately standard-normal float64 deviates of ``shape`` from ``rng`` (one integer draw)."""
    return _NORMAL_LEVELS.take(rng.integers(0, 2**16, size=shape, dtype=np.uint16))


def _check(name: str, value: object, lo: float, hi: float, *, lo_open: bool = False) -> None:
    """Raise a ValueError naming ``ImagingParams.<name>`` unless ``lo (<|<=) value <= hi``."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
        bracket = "(" if lo_open else "["
        raise ValueError(f"ImagingParams.{name} must be in {bracket}{lo}, {hi}], got {value!r}")


def _pair(name: str, value: object, bound: float) -> tuple[float, float]:
    """Validate an (x, y) pair with both components in [-bound, bound]; return it as floats."""
    try:
        x, y = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"ImagingParams.{name} must be an (x, y) pair of numbers, got {value!r}") from None
    for comp, v in (("x", x), ("y", y)):
        if not (math.isfinite(v) and abs(v) <= bound):
            raise ValueError(
                f"ImagingParams.{name} {comp} component must be in [-{bound}, {bound}], got {value!r}"
            )
    return x, y


@dataclass(frozen=True)
class ImagingParams:
    """How the (simulated) tip images the surface. Defaults are the paper's tip 1 (see
    ``atomlib.sim.presets.TIP_PRESETS``)."""

    bump_height_nm: float = 0.10
    """Apparent height of an isolated adatom above the substrate, nm."""
    fwhm_nm: float = 0.8
    """Apparent full width at half maximum of an adatom bump, nm."""
    noise_nm: float = 0.002
    """RMS white pixel noise of the forward image, nm."""
    bwd_noise_nm: float | None = None
    """RMS white pixel noise of the backward image, nm (None: same as ``noise_nm``)."""
    line_offset_nm: float = 0.003
    """RMS of the random z offset of each scan line (shared by its forward and backward pass), nm."""
    tilt_nm_per_nm: tuple[float, float] = (0.01, -0.006)
    """Slope of the sample plane along x and y, nm of height per nm."""
    fwd_bwd_shift_nm: float = 0.01
    """Forward image shows features at +shift along x, backward at −shift (tip lag / hysteresis), nm."""
    drift_nm_per_s: tuple[float, float] = (0.0, 0.0)
    """Sample drift velocity (x, y) during the scan, nm/s (1 nm/h ≈ 2.8e-4 nm/s)."""
    scan_time_s: float = 60.0
    """Duration of one frame (forward + backward of all lines), s."""
    corrugation_nm: float = 0.0005
    """Amplitude of a sample-fixed plane-wave background corrugation (surface-state standing waves), nm."""
    corrugation_period_nm: float = 3.8
    """Period of the background corrugation, nm (≈ λF/2 of the Ag(111) surface state)."""
    corrugation_angle_deg: float = 30.0
    """Direction of the corrugation wave vector, degrees from +x."""

    def __post_init__(self) -> None:
        _check("bump_height_nm", self.bump_height_nm, 0.0, 1.0, lo_open=True)
        _check("fwhm_nm", self.fwhm_nm, 0.05, 10.0)
        _check("noise_nm", self.noise_nm, 0.0, 0.1)
        if self.bwd_noise_nm is not None:
            _check("bwd_noise_nm", self.bwd_noise_nm, 0.0, 0.1)
        _check("line_offset_nm", self.line_offset_nm, 0.0, 0.1)
        object.__setattr__(self, "tilt_nm_per_nm", _pair("tilt_nm_per_nm", self.tilt_nm_per_nm, 0.2))
        _check("fwd_bwd_shift_nm", self.fwd_bwd_shift_nm, -0.5, 0.5)
        # 0.01 nm/s = 36 nm/h, far beyond any usable low-temperature STM; larger values are a units mistake.
        object.__setattr__(self, "drift_nm_per_s", _pair("drift_nm_per_s", self.drift_nm_per_s, 0.01))
        _check("scan_time_s", self.scan_time_s, 0.0, 3600.0, lo_open=True)
        _check("corrugation_nm", self.corrugation_nm, 0.0, 0.02)
        _check("corrugation_period_nm", self.corrugation_period_nm, 0.1, 1000.0)
        _check("corrugation_angle_deg", self.corrugation_angle_deg, -360.0, 360.0)

    @property
    def sigma_nm(self) -> float:
        """Gaussian σ of a bump, nm."""
        return self.fwhm_nm / _FWHM_PER_SIGMA


def _as_positions(adatoms_nm: object) -> np.ndarray:
    p = np.asarray(adatoms_nm, dtype=float)
    if p.size == 0:
        return np.zeros((0, 2))
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"adatoms_nm must be a finite (n, 2) array of (x, y) in nm, got shape {p.shape}")
    return p


def scan_mid_positions_nm(adatoms_nm: object, imaging: ImagingParams) -> np.ndarray:
    """Adatom positions at the middle of the frame's acquisition: ``pos + drift · scan_time_s / 2``, nm.

    This is what vision is expected to recover from a drifting scan whose atoms were at ``adatoms_nm`` when
    the frame started. (Strictly, an atom is imaged when the tip passes over it, i.e. at the time of *its*
    rows; the difference is ≤ |drift| · scan_time_s / 2, below 0.01 nm for drift ≤ 1 nm/h and 60 s frames.)
    """
    p = _as_positions(adatoms_nm)
    return p + np.asarray(imaging.drift_nm_per_s) * (imaging.scan_time_s / 2.0)


def render_scan(
    adatoms_nm: object,
    region: ScanRegion,
    imaging: ImagingParams,
    rng: np.random.Generator,
    *,
    time_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the forward and backward topography of adatoms in a scan frame.

    Parameters
    ----------
    adatoms_nm : (n, 2) array_like
        Adatom (x, y) positions in the instrument frame at the *start* of the scan, nm. May be empty.
    region : ScanRegion
        The frame (centre, edge length, pixels).
    imaging : ImagingParams
        Tip-dependent imaging parameters (bump shape, noise, tilt, shift, drift, frame duration).
    rng : numpy.random.Generator
        The only source of randomness (pixel noise and line offsets).
    time_s : float, optional
        Start time of the scan, s, counted from when the sample frame coincided with the instrument frame.
        Only the sample-fixed background corrugation depends on it (it has drifted by
        ``drift · time_s`` since); the adatoms are already given at the scan start.

    Returns
    -------
    forward_nm, backward_nm : numpy.ndarray
        ``(pixels, pixels)`` float64 apparent heights, nm, ``[row, column]`` with row 0 at low y. Heights are
        relative to the plane through the frame centre (the z offset of a real STM is arbitrary too).
    """
    pos = _as_positions(adatoms_nm)
    n_px = region.pixels
    xs, ys = region.pixel_centers_nm()
    cx, cy = region.center_nm
    vx, vy = imaging.drift_nm_per_s
    shift = imaging.fwd_bwd_shift_nm
    t_row = (np.arange(n_px) + 0.5) * (imaging.scan_time_s / n_px)  # s after the start, per row

    # The substrate, common to both images: tilted plane, line offsets and background corrugation, as one
    # rank-4 product  base[r, c] = Σ_i rows[r, i] · cols[i, c].
    # The two passes of a line are taken back to back, so they share the line's z offset (slow z creep).
    tx, ty = imaging.tilt_nm_per_nm
    line_offsets = imaging.line_offset_nm * rng.standard_normal(n_px)
    rows = np.zeros((n_px, 4))
    cols = np.zeros((4, n_px))
    rows[:, 0] = ty * (ys - cy) + line_offsets
    cols[0] = 1.0
    rows[:, 1] = 1.0
    cols[1] = tx * (xs - cx)
    if imaging.corrugation_nm > 0:
        # A plane wave fixed to the sample, which at row time t has moved by drift · (time_s + t):
        # cos(kx·x + φ_r) = cos(kx·x)·cos(φ_r) − sin(kx·x)·sin(φ_r). The forward/backward shift is ignored
        # here: on a 3.8 nm wave of 0.5 pm it changes heights by < 0.01 pm.
        k = 2.0 * math.pi / imaging.corrugation_period_nm
        ang = math.radians(imaging.corrugation_angle_deg)
        kx, ky = k * math.cos(ang), k * math.sin(ang)
        t_abs = time_s + t_row
        phi = ky * (ys - vy * t_abs) - kx * vx * t_abs
        rows[:, 2] = imaging.corrugation_nm * np.cos(phi)
        rows[:, 3] = -imaging.corrugation_nm * np.sin(phi)
        cols[2] = np.cos(kx * xs)
        cols[3] = np.sin(kx * xs)
    base = rows @ cols

    # Independent white pixel noise for both images, drawn in one call.
    images = _unit_normal(rng, (2, n_px, n_px))
    images[0] *= imaging.noise_nm
    images[1] *= imaging.noise_nm if imaging.bwd_noise_nm is None else imaging.bwd_noise_nm
    images += base
    fwd, bwd = images[0], images[1]

    # Adatom bumps, each evaluated only in the window of pixels within _CUTOFF_SIGMA·σ of its track.
    sigma = imaging.sigma_nm
    inv2s2 = 1.0 / (2.0 * sigma * sigma)
    reach = _CUTOFF_SIGMA * sigma
    pix = region.pixel_nm
    x_first, y_first = xs[0], ys[0]
    for ax, ay in pos:
        # The apparent centre moves by drift·t during the frame: bound its track conservatively.
        track_x = (ax, ax + vx * imaging.scan_time_s)
        track_y = (ay, ay + vy * imaging.scan_time_s)
        c0 = max(math.floor((min(track_x) - abs(shift) - reach - x_first) / pix), 0)
        c1 = min(math.ceil((max(track_x) + abs(shift) + reach - x_first) / pix) + 1, n_px)
        r0 = max(math.floor((min(track_y) - reach - y_first) / pix), 0)
        r1 = min(math.ceil((max(track_y) + reach - y_first) / pix) + 1, n_px)
        if c0 >= c1 or r0 >= r1:
            continue  # too far outside the frame to leave a visible tail
        t = t_row[r0:r1]
        gy = imaging.bump_height_nm * np.exp(-((ys[r0:r1] - ay - vy * t) ** 2) * inv2s2)
        # Row-dependent x centre (x drift) makes the bump a sheared, not separable, Gaussian; the window is
        # small (≈ 50 × 50 px for 0.8 nm FWHM), so the direct 2-D evaluation is cheap.
        dx = xs[None, c0:c1] - (ax + vx * t)[:, None]
        fwd[r0:r1, c0:c1] += gy[:, None] * np.exp(-((dx - shift) ** 2) * inv2s2)
        bwd[r0:r1, c0:c1] += gy[:, None] * np.exp(-((dx + shift) ** 2) * inv2s2)
    return fwd, bwd
