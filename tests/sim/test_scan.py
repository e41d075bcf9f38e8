"""Tests for atomlib.sim.scan: the simulated STM's forward/backward topography."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from atomlib.instrument import ScanRegion
from atomlib.sim.presets import TIP_PRESETS
from atomlib.sim.scan import ImagingParams, render_scan, scan_mid_positions_nm

REGION = ScanRegion((10.0, -4.0), 7.0, 128)
# Everything off except the bumps: images are then exact and comparisons can be tight.
CLEAN = ImagingParams(
    noise_nm=0.0,
    line_offset_nm=0.0,
    tilt_nm_per_nm=(0.0, 0.0),
    fwd_bwd_shift_nm=0.0,
    corrugation_nm=0.0,
)


def pixel_of(region: ScanRegion, point_nm) -> tuple[int, int]:
    """(row, col) of the pixel whose centre is nearest to a point."""
    xs, ys = region.pixel_centers_nm()
    return int(np.argmin(np.abs(ys - point_nm[1]))), int(np.argmin(np.abs(xs - point_nm[0])))


def centroid_nm(image: np.ndarray, region: ScanRegion) -> np.ndarray:
    """Height-weighted centroid (x, y) of a background-free image, nm."""
    xs, ys = region.pixel_centers_nm()
    w = image.sum()
    return np.array([(image.sum(axis=0) * xs).sum() / w, (image.sum(axis=1) * ys).sum() / w])


@pytest.mark.parametrize("pixels", [32, 128])
def test_shapes_and_dtype(pixels):
    region = ScanRegion((0.0, 0.0), 7.0, pixels)
    fwd, bwd = render_scan(np.array([[0.3, -0.2]]), region, ImagingParams(), np.random.default_rng(0))
    for img in (fwd, bwd):
        assert img.shape == (pixels, pixels)
        assert img.dtype in (np.float32, np.float64)


def test_same_rng_state_gives_identical_images_and_another_seed_does_not():
    atoms = np.array([[10.2, -3.7], [8.9, -5.0]])
    a = render_scan(atoms, REGION, TIP_PRESETS["tip3"].imaging, np.random.default_rng(42))
    b = render_scan(atoms, REGION, TIP_PRESETS["tip3"].imaging, np.random.default_rng(42))
    c = render_scan(atoms, REGION, TIP_PRESETS["tip3"].imaging, np.random.default_rng(43))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    # Forward and backward noise are independent draws.
    assert not np.array_equal(a[0] - a[1], np.zeros_like(a[0]))


def test_bump_maximum_sits_on_the_atom_with_the_configured_height():
    xs, ys = REGION.pixel_centers_nm()
    atom = np.array([xs[70], ys[51]])  # exactly on a pixel centre
    fwd, bwd = render_scan(atom[None], REGION, CLEAN, np.random.default_rng(0))
    for img in (fwd, bwd):
        assert np.unravel_index(np.argmax(img), img.shape) == (51, 70)
        assert img.max() == pytest.approx(CLEAN.bump_height_nm, rel=1e-9)
        # Half maximum at FWHM/2 from the centre (along the row through the atom).
        profile = img[51]
        half = CLEAN.fwhm_nm / 2
        assert np.interp(atom[0] + half, xs, profile) == pytest.approx(CLEAN.bump_height_nm / 2, rel=0.01)
    # Off-grid atom: the brightest pixel is the one nearest to it.
    atom2 = np.array([9.123, -3.456])
    fwd, _ = render_scan(atom2[None], REGION, CLEAN, np.random.default_rng(0))
    assert np.unravel_index(np.argmax(fwd), fwd.shape) == pixel_of(REGION, atom2)


def test_forward_shows_features_at_plus_shift_backward_at_minus_shift():
    shift = 0.05
    imaging = replace(CLEAN, fwd_bwd_shift_nm=shift)
    atom = np.array([10.13, -4.21])
    fwd, bwd = render_scan(atom[None], REGION, imaging, np.random.default_rng(0))
    cf, cb = centroid_nm(fwd, REGION), centroid_nm(bwd, REGION)
    assert cf[0] - atom[0] == pytest.approx(+shift, abs=1e-4)
    assert cb[0] - atom[0] == pytest.approx(-shift, abs=1e-4)
    assert cf[1] == pytest.approx(atom[1], abs=1e-4)
    # Averaging the two passes cancels the shift.
    np.testing.assert_allclose((cf + cb) / 2, atom, atol=1e-4)


def test_drift_moves_the_apparent_position_row_by_row():
    v = np.array([0.004, -0.002])  # nm/s: exaggerated (0.24 nm over the frame) so the effect is clear
    imaging = replace(CLEAN, drift_nm_per_s=tuple(v), scan_time_s=60.0)
    atom = np.array([10.0, -4.0])
    still, _ = render_scan(atom[None], REGION, CLEAN, np.random.default_rng(0))
    moving, _ = render_scan(atom[None], REGION, imaging, np.random.default_rng(0))
    # The atom sits at the frame centre, imaged around the middle of the frame: t ≈ 30 s.
    shift = centroid_nm(moving, REGION) - centroid_nm(still, REGION)
    np.testing.assert_allclose(shift, v * 30.0, atol=0.01)
    assert np.hypot(*shift) > 0.1  # it does move
    # Within the frame the x position of row r follows pos + vx · t_r.
    xs, ys = REGION.pixel_centers_nm()
    t_row = (np.arange(REGION.pixels) + 0.5) / REGION.pixels * imaging.scan_time_s
    rows = [r for r in range(REGION.pixels) if abs(ys[r] - (atom[1] + v[1] * t_row[r])) < 0.2]
    x_row = [(moving[r] * xs).sum() / moving[r].sum() for r in rows]
    np.testing.assert_allclose(x_row, atom[0] + v[0] * t_row[rows], atol=1e-4)


def test_scan_mid_positions_add_half_a_frame_of_drift():
    imaging = replace(CLEAN, drift_nm_per_s=(2e-4, -1e-4), scan_time_s=80.0)
    atoms = np.array([[1.0, 2.0], [-3.0, 0.5]])
    np.testing.assert_allclose(scan_mid_positions_nm(atoms, imaging), atoms + [[0.008, -0.004]])
    assert scan_mid_positions_nm(np.zeros((0, 2)), imaging).shape == (0, 2)


def test_empty_frame_is_the_tilted_plane():
    tilt = (0.012, -0.007)
    imaging = replace(CLEAN, tilt_nm_per_nm=tilt)
    fwd, bwd = render_scan(np.zeros((0, 2)), REGION, imaging, np.random.default_rng(0))
    xs, ys = REGION.pixel_centers_nm()
    plane = tilt[0] * (xs[None, :] - REGION.center_nm[0]) + tilt[1] * (ys[:, None] - REGION.center_nm[1])
    np.testing.assert_allclose(fwd, plane, atol=1e-12)
    np.testing.assert_allclose(bwd, plane, atol=1e-12)
    # With noise, what is left after the plane is the pixel noise and line offsets, nothing else.
    noisy = replace(TIP_PRESETS["tip1"].imaging, tilt_nm_per_nm=tilt, corrugation_nm=0.0)
    fwd, bwd = render_scan([], REGION, noisy, np.random.default_rng(1))
    for img in (fwd, bwd):
        res = img - plane
        res -= res.mean(axis=1, keepdims=True)  # line offsets
        assert res.std() == pytest.approx(noisy.noise_nm, rel=0.05)
    line_offsets = (fwd - plane).mean(axis=1)
    assert line_offsets.std() == pytest.approx(noisy.line_offset_nm, rel=0.25)


def test_backward_noise_can_differ():
    imaging = replace(CLEAN, noise_nm=0.001, bwd_noise_nm=0.004)
    fwd, bwd = render_scan([], REGION, imaging, np.random.default_rng(3))
    assert fwd.std() == pytest.approx(0.001, rel=0.05)
    assert bwd.std() == pytest.approx(0.004, rel=0.05)


def test_far_atoms_leave_no_trace_and_edge_atoms_a_partial_bump():
    rng_state = 7
    far = np.array([[REGION.center_nm[0] + 30.0, REGION.center_nm[1]]])
    empty = render_scan([], REGION, TIP_PRESETS["tip1"].imaging, np.random.default_rng(rng_state))
    with_far = render_scan(far, REGION, TIP_PRESETS["tip1"].imaging, np.random.default_rng(rng_state))
    np.testing.assert_array_equal(empty[0], with_far[0])
    # An atom just outside the left edge still shows its flank at the edge.
    outside = np.array([[REGION.origin_nm[0] - 0.3, REGION.center_nm[1]]])
    fwd, _ = render_scan(outside, REGION, CLEAN, np.random.default_rng(0))
    assert fwd[:, 0].max() > 0.3 * CLEAN.bump_height_nm
    assert np.all(np.isfinite(fwd))


def test_overlapping_bumps_add():
    a, b = np.array([10.0, -4.0]), np.array([10.5, -4.0])
    fa, _ = render_scan(a[None], REGION, CLEAN, np.random.default_rng(0))
    fb, _ = render_scan(b[None], REGION, CLEAN, np.random.default_rng(0))
    fab, _ = render_scan(np.stack([a, b]), REGION, CLEAN, np.random.default_rng(0))
    np.testing.assert_allclose(fab, fa + fb, atol=1e-15)


def test_corrugation_is_fixed_to_the_sample_and_drifts_with_it():
    imaging = replace(
        CLEAN,
        corrugation_nm=0.002,
        corrugation_period_nm=2.0,
        corrugation_angle_deg=0.0,
        drift_nm_per_s=(0.001, 0.0),
    )
    a, _ = render_scan([], REGION, imaging, np.random.default_rng(0), time_s=0.0)
    b, _ = render_scan([], REGION, imaging, np.random.default_rng(0), time_s=1000.0)  # moved by 1 nm
    assert a.max() == pytest.approx(0.002, rel=0.02)
    # Half a period of drift inverts the wave.
    np.testing.assert_allclose(b, -a, atol=1e-9)


def test_presets_follow_the_paper_tips():
    assert (TIP_PRESETS["tip1"].imaging.fwhm_nm, TIP_PRESETS["tip1"].imaging.bump_height_nm) == (0.8, 0.10)
    assert (TIP_PRESETS["tip2"].imaging.fwhm_nm, TIP_PRESETS["tip2"].imaging.noise_nm) == (0.7, 0.0015)
    assert (TIP_PRESETS["tip3"].imaging.fwhm_nm, TIP_PRESETS["tip3"].imaging.bump_height_nm) == (1.0, 0.08)
    assert ImagingParams().sigma_nm == pytest.approx(0.8 / (2 * math.sqrt(2 * math.log(2))))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("bump_height_nm", 0.0),
        ("bump_height_nm", float("nan")),
        ("fwhm_nm", -0.8),
        ("noise_nm", -0.001),
        ("noise_nm", float("inf")),
        ("bwd_noise_nm", 1.0),
        ("line_offset_nm", -1.0),
        ("tilt_nm_per_nm", (0.01,)),
        ("tilt_nm_per_nm", (0.5, 0.0)),
        ("fwd_bwd_shift_nm", 2.0),
        ("fwd_bwd_shift_nm", "0.01"[::-1]),
        ("drift_nm_per_s", (1.0, 0.0)),  # 3.6 µm/h: a units mistake
        ("drift_nm_per_s", "fast"),
        ("scan_time_s", 0.0),
        ("corrugation_nm", 0.5),
        ("corrugation_period_nm", 0.0),
    ],
)
def test_bad_imaging_params_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ImagingParams(**{field: value})


def test_bad_adatom_array_raises():
    with pytest.raises(ValueError, match="adatoms_nm"):
        render_scan(np.array([1.0, 2.0, 3.0]), REGION, CLEAN, np.random.default_rng(0))
    with pytest.raises(ValueError, match="adatoms_nm"):
        render_scan(np.array([[np.nan, 0.0]]), REGION, CLEAN, np.random.default_rng(0))


@settings(max_examples=40, deadline=None)
@given(
    atoms=st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), max_size=4),
    drift=st.tuples(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01)),
    tilt=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)),
    fwhm=st.floats(0.05, 10.0),
    pixels=st.integers(8, 64),
    seed=st.integers(0, 2**32 - 1),
)
def test_render_is_finite_for_any_valid_input(atoms, drift, tilt, fwhm, pixels, seed):
    imaging = ImagingParams(fwhm_nm=fwhm, drift_nm_per_s=drift, tilt_nm_per_nm=tilt)
    region = ScanRegion((1.0, -2.0), 7.0, pixels)
    fwd, bwd = render_scan(np.array(atoms).reshape(-1, 2), region, imaging, np.random.default_rng(seed))
    assert fwd.shape == bwd.shape == (pixels, pixels)
    assert np.all(np.isfinite(fwd)) and np.all(np.isfinite(bwd))
    # Heights stay within the plane's span plus the stacked bumps and a generous noise margin.
    span = 7.0 * (abs(tilt[0]) + abs(tilt[1])) + len(atoms) * imaging.bump_height_nm + 0.1
    assert np.abs(fwd).max() < span
