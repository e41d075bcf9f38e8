"""Tests for atomlib.vision: levelling, detection, sub-pixel fits and whole-scan adatom positions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from atomlib.instrument import Scan, ScanRegion
from atomlib.sim.presets import TIP_PRESETS
from atomlib.sim.scan import ImagingParams, render_scan, scan_mid_positions_nm
from atomlib.vision import (
    VisionError,
    detect_adatoms,
    locate_adatom,
    locate_adatoms,
    refine_subpixel,
    remove_background,
)

MAX_DRIFT_NM_PER_S = 1.0 / 3600  # 1 nm/h
CLEAN = ImagingParams(
    noise_nm=0.0, line_offset_nm=0.0, tilt_nm_per_nm=(0.0, 0.0), fwd_bwd_shift_nm=0.0, corrugation_nm=0.0
)


def make_scan(atoms_nm, region: ScanRegion, imaging: ImagingParams, seed: int = 0) -> Scan:
    fwd, bwd = render_scan(
        np.asarray(atoms_nm, dtype=float).reshape(-1, 2), region, imaging, np.random.default_rng(seed)
    )
    return Scan(fwd, bwd, region, bias_mV=500.0)


def random_atoms(rng: np.random.Generator, centre: np.ndarray, n: int) -> np.ndarray:
    """One atom within ±1.5 nm of the centre, or n ≥ 2 within ±2 nm, pairwise ≥ 1 nm apart."""
    if n == 1:
        return centre + rng.uniform(-1.5, 1.5, (1, 2))
    while True:
        atoms = centre + rng.uniform(-2.0, 2.0, (n, 2))
        d = np.hypot(*(atoms[:, None, :] - atoms[None, :, :]).transpose(2, 0, 1))
        if d[np.triu_indices(n, 1)].min() >= 1.0:
            return atoms


def random_imaging(rng: np.random.Generator, tip: str) -> ImagingParams:
    speed, angle = rng.uniform(0, MAX_DRIFT_NM_PER_S), rng.uniform(0, 2 * np.pi)
    return replace(
        TIP_PRESETS[tip].imaging,
        drift_nm_per_s=(speed * np.cos(angle), speed * np.sin(angle)),
        tilt_nm_per_nm=tuple(rng.uniform(-0.03, 0.03, 2)),
    )


def test_acceptance_rms_error_per_tip_is_below_0p02_nm():
    """≥ 500 rendered 7 nm, 128 px scans: every adatom found, rms error ≤ 0.02 nm per tip condition."""
    rng = np.random.default_rng(20240611)
    scans_per_tip = 200
    report, failures = {}, []
    for tip in ("tip1", "tip2", "tip3"):
        errors = []
        for k in range(scans_per_tip):
            centre = rng.uniform(-100.0, 100.0, 2)
            region = ScanRegion(tuple(centre), 7.0, 128)
            imaging = random_imaging(rng, tip)
            n_atoms = 1 if k % 4 else int(rng.integers(2, 4))  # a quarter of the scans hold 2–3 atoms
            atoms = random_atoms(rng, centre, n_atoms)
            scan = make_scan(atoms, region, imaging, seed=int(rng.integers(2**32)))
            found = locate_adatoms(scan)
            truth = scan_mid_positions_nm(atoms, imaging)
            if len(found) != n_atoms:
                failures.append(f"{tip} scan {k}: {len(found)} detections for {n_atoms} atoms")
                continue
            d = np.hypot(*(found[:, None, :] - truth[None, :, :]).transpose(2, 0, 1))  # found × truth
            nearest = d.min(axis=0)
            if np.any(nearest > 0.1) or len(set(d.argmin(axis=0))) != n_atoms:
                failures.append(
                    f"{tip} scan {k}: an atom matched no detection (errors {nearest.round(3)} nm)"
                )
            errors.extend(nearest)
        errors = np.asarray(errors)
        report[tip] = (float(np.sqrt(np.mean(errors**2))), float(errors.max()), errors.size)
    summary = "; ".join(
        f"{t}: rms {r:.4f} nm, max {m:.4f} nm over {n} atoms" for t, (r, m, n) in report.items()
    )
    print(summary)
    assert not failures, f"{len(failures)} scans failed: {failures[:5]} ({summary})"
    assert all(r <= 0.02 for r, _, _ in report.values()), f"rms error above 0.02 nm: {summary}"


@pytest.mark.parametrize("tip", ["tip1", "tip2", "tip3"])
def test_no_false_detections_on_empty_scans(tip):
    rng = np.random.default_rng(5)
    for seed in range(20):
        scan = make_scan(
            [], ScanRegion(tuple(rng.uniform(-50, 50, 2)), 7.0, 128), random_imaging(rng, tip), seed
        )
        assert locate_adatoms(scan).shape == (0, 2)
        assert len(detect_adatoms(remove_background(scan.forward_nm), scan.region.pixel_nm)) == 0
        with pytest.raises(VisionError, match="no adatom"):
            locate_adatom(scan)


def test_remove_background_levels_tilt_and_line_offsets_to_zero():
    region = ScanRegion((3.0, 4.0), 7.0, 128)
    imaging = replace(TIP_PRESETS["tip1"].imaging, tilt_nm_per_nm=(0.04, -0.03), line_offset_nm=0.01)
    atoms = np.array([[2.0, 3.5], [4.1, 5.0]])
    scan = make_scan(atoms, region, imaging, seed=3)
    levelled = remove_background(scan.forward_nm)
    xs, ys = region.pixel_centers_nm()
    far = np.min([np.hypot(xs[None, :] - a[0], ys[:, None] - a[1]) for a in atoms], axis=0) > 1.5
    substrate = levelled[far]
    assert abs(np.mean(substrate)) < 2e-4  # nm
    assert np.std(substrate) == pytest.approx(imaging.noise_nm, rel=0.15)  # only the pixel noise is left
    # Per-line offsets gone: line means of the substrate scatter like noise / √(pixels per line), not 10 pm.
    line_means = np.array([row[m].mean() for row, m in zip(levelled, far) if m.sum() > 50])
    assert line_means.std() < 0.001
    # The adatoms are untouched: heights ≈ bump height above ≈ 0.
    r, c = np.unravel_index(np.argmax(levelled), levelled.shape)
    assert levelled[r, c] == pytest.approx(imaging.bump_height_nm, abs=0.01)


def test_detect_respects_height_and_separation():
    region = ScanRegion((0.0, 0.0), 7.0, 128)
    atoms = np.array([[-1.5, 0.0], [1.5, 0.0]])
    levelled = remove_background(make_scan(atoms, region, TIP_PRESETS["tip2"].imaging).forward_nm)
    peaks = detect_adatoms(levelled, region.pixel_nm)
    xs, _ys = region.pixel_centers_nm()
    assert sorted(xs[peaks[:, 1]].round(1).tolist()) == [-1.5, 1.5]
    assert detect_adatoms(levelled, region.pixel_nm, min_height_nm=0.2).shape == (0, 2)
    assert len(detect_adatoms(levelled, region.pixel_nm, min_separation_nm=3.5)) == 1


def test_refine_subpixel_is_exact_on_clean_bumps_and_deblends_close_pairs():
    region = ScanRegion((0.0, 0.0), 7.0, 128)
    for imaging in (CLEAN, replace(CLEAN, fwhm_nm=1.0, bump_height_nm=0.08)):
        atoms = (
            np.array([[0.0123, -0.0371]]) if imaging is CLEAN else np.array([[-0.51, 0.03], [0.49, -0.04]])
        )
        img = make_scan(atoms, region, imaging).forward_nm
        peaks = detect_adatoms(img, region.pixel_nm)
        assert len(peaks) == len(atoms)
        pos = refine_subpixel(img, peaks, region.pixel_nm) + region.origin_nm
        pos = pos[np.argsort(pos[:, 0])]
        np.testing.assert_allclose(pos, atoms, atol=1e-3)


def test_unmatched_detections_are_dropped_unless_asked_for():
    region = ScanRegion((0.0, 0.0), 7.0, 128)
    imaging = TIP_PRESETS["tip1"].imaging
    with_atom = make_scan([[0.4, 0.2]], region, imaging, seed=1)
    without = make_scan([], region, imaging, seed=2)
    half = Scan(with_atom.forward_nm, without.backward_nm, region, bias_mV=500.0)
    assert locate_adatoms(half).shape == (0, 2)
    kept = locate_adatoms(half, keep_unmatched=True)
    np.testing.assert_allclose(kept, [[0.4 + imaging.fwd_bwd_shift_nm, 0.2]], atol=0.02)


def test_locate_adatom_picks_the_nearest():
    region = ScanRegion((20.0, 20.0), 7.0, 128)
    atoms = np.array([[18.5, 19.0], [21.0, 21.5], [20.6, 19.4]])
    scan = make_scan(atoms, region, TIP_PRESETS["tip1"].imaging, seed=11)
    found = locate_adatoms(scan)
    assert np.all(np.diff(found[:, 0]) > 0)  # sorted by x
    for atom in atoms:
        np.testing.assert_allclose(locate_adatom(scan, atom + [0.3, -0.2]), atom, atol=0.02)
    # Default: nearest to the frame centre.
    np.testing.assert_allclose(locate_adatom(scan), atoms[2], atol=0.02)
    np.testing.assert_allclose(locate_adatom(scan, (20.0, 20.0), max_distance_nm=1.0), atoms[2], atol=0.02)
    with pytest.raises(VisionError, match="within 0.2 nm"):
        locate_adatom(scan, (20.0, 20.0), max_distance_nm=0.2)


@pytest.mark.parametrize("tip", ["tip1", "tip3"])
@pytest.mark.parametrize("offset", [(-2.5, 0.0), (2.5, 0.0), (0.0, -2.5), (0.0, 2.5), (2.5, 2.5)])
def test_adatom_1nm_from_the_edge_is_found(tip, offset):
    region = ScanRegion((-7.0, 3.0), 7.0, 128)  # half width 3.5 nm: offset 2.5 nm is 1 nm from the edge
    imaging = replace(TIP_PRESETS[tip].imaging, tilt_nm_per_nm=(0.01, 0.02))
    atom = np.asarray(region.center_nm) + offset
    scan = make_scan(atom[None], region, imaging, seed=4)
    np.testing.assert_allclose(locate_adatom(scan, atom), atom, atol=0.02)
    assert len(locate_adatoms(scan)) == 1


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.full((64, 64), np.nan), "non-finite"),
        (np.zeros((0, 0)), "empty"),
        (np.zeros(64), "2-D"),
        (np.zeros((2, 64, 64)), "2-D"),
        (np.zeros((2, 2)), "at least"),
        ([["a", "b"]], "2-D array"),
    ],
)
def test_bad_images_raise_vision_error(image, match):
    for call in (
        lambda: remove_background(image),
        lambda: detect_adatoms(image, 0.05),
        lambda: refine_subpixel(image, np.zeros((0, 2), int), 0.05),
    ):
        with pytest.raises(VisionError, match=match):
            call()


def test_bad_scans_raise_vision_error():
    region = ScanRegion((0.0, 0.0), 7.0, 128)
    good = make_scan([[0.0, 0.0]], region, TIP_PRESETS["tip1"].imaging)
    nan_img = good.forward_nm.copy()
    nan_img[10, 20] = np.nan
    with pytest.raises(VisionError, match="forward_nm.*non-finite"):
        locate_adatoms(Scan(nan_img, good.backward_nm, region, 500.0))
    with pytest.raises(VisionError, match="backward_nm.*shape"):
        locate_adatoms(Scan(good.forward_nm, good.backward_nm[:64], region, 500.0))
    assert issubclass(VisionError, ValueError)


def test_bad_parameters_raise():
    img = np.zeros((32, 32))
    with pytest.raises(ValueError, match="pixel_nm"):
        detect_adatoms(img, 0.0)
    with pytest.raises(ValueError, match="min_height_nm"):
        detect_adatoms(img, 0.05, min_height_nm=-1.0)
    with pytest.raises(ValueError, match="peaks"):
        refine_subpixel(img, np.array([[40, 3]]), 0.05)
    scan = make_scan([], ScanRegion((0.0, 0.0), 7.0, 32), CLEAN)
    with pytest.raises(ValueError, match="near_nm"):
        locate_adatom(scan, near_nm=(np.nan, 0.0))


def test_averaging_forward_and_backward_cancels_the_tip_lag_shift():
    region = ScanRegion((0.0, 0.0), 7.0, 128)
    imaging = replace(TIP_PRESETS["tip2"].imaging, fwd_bwd_shift_nm=0.05)  # 5× the default, to make it plain
    atom = np.array([0.31, -0.42])
    scan = make_scan(atom[None], region, imaging, seed=9)
    np.testing.assert_allclose(locate_adatom(scan), atom, atol=0.005)
    # Each image alone is off by ±shift along x.
    for image, sign in ((scan.forward_nm, +1), (scan.backward_nm, -1)):
        levelled = remove_background(image)
        pos = refine_subpixel(levelled, detect_adatoms(levelled, region.pixel_nm), region.pixel_nm)[0]
        np.testing.assert_allclose(pos + region.origin_nm, atom + [sign * 0.05, 0.0], atol=0.005)


@pytest.mark.parametrize("tip", ["tip1", "tip3"])
def test_a_row_of_three_atoms_1nm_apart_is_deblended(tip):
    region = ScanRegion((5.0, 5.0), 7.0, 128)
    atoms = np.array([[4.0, 5.1], [5.0, 4.95], [6.0, 5.05]])
    errors = []
    for seed in range(10):
        found = locate_adatoms(make_scan(atoms, region, TIP_PRESETS[tip].imaging, seed))
        assert found.shape == (3, 2)
        errors.append(np.hypot(*(found - atoms).T))  # both sorted by x
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert rms < 0.01, f"{tip}: rms {rms:.4f} nm for atoms 1 nm apart"


def test_a_dense_frame_is_levelled_and_fully_found():
    region = ScanRegion((0.0, 0.0), 7.0, 128)
    grid = np.array([(x, y) for x in (-2.2, 0.0, 2.2) for y in (-2.2, 0.0, 2.2)])
    atoms = grid + np.random.default_rng(1).uniform(-0.2, 0.2, grid.shape)
    imaging = replace(TIP_PRESETS["tip1"].imaging, tilt_nm_per_nm=(0.03, -0.02))
    found = locate_adatoms(make_scan(atoms, region, imaging, seed=2))
    assert found.shape == (9, 2)
    d = np.hypot(*(found[:, None, :] - atoms[None, :, :]).transpose(2, 0, 1)).min(axis=0)
    assert d.max() < 0.02


def test_refine_subpixel_keeps_the_pixel_centre_where_there_is_no_bump():
    img = np.zeros((32, 32))
    pos = refine_subpixel(img, np.array([[10, 20]]), 0.1)
    np.testing.assert_allclose(pos, [[2.05, 1.05]])


def test_log_quadratic_fit_rejects_nearly_flat_patches_without_overflow():
    """A nearly flat selection (tiny curvature) once gave a centre and height far outside the patch and an
    OverflowError in exp(); it must be rejected as 'not a bump'."""
    from atomlib.subpixel import fit_log_quadratic

    n = 15
    g = np.arange(n) * 0.055
    xx, yy = np.meshgrid(g, g)
    patch = 0.05 * np.exp(-1e-6 * ((xx - 40.0) ** 2 + (yy - 40.0) ** 2))  # maximum 40 nm away
    select = np.ones((n, n), dtype=bool)
    assert fit_log_quadratic(patch, g, g, 0.4, 0.4, select) is None
