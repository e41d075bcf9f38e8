"""Tests of atomlib.sim.microscope.SimulatedMicroscope: the simulated twin of a real Microscope backend."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from atomlib.instrument import (
    GroundTruth,
    Manipulation,
    Microscope,
    SafetyError,
    SafetyLimits,
    Scan,
    ScanRegion,
)
from atomlib.lattice import Lattice
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.physics import PhysicsConstants
from atomlib.sim.presets import SPECIES_PRESETS, TIP_PRESETS
from atomlib.sim.trace import samples_for_travel

A = 0.288
REGION = ScanRegion((0.0, 0.0), 7.0, 64)


def _sim(**kw) -> SimulatedMicroscope:
    kw.setdefault("seed", 0)
    return SimulatedMicroscope(**kw)


def _state(m: SimulatedMicroscope):
    return (m.true_adatom_positions_nm().copy(), m.time_s, m.n_manipulations, m.n_scans, m.tip,
            list(m.tip_history), m.rng.bit_generator.state)


def _assert_same_state(a, b):
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]


# -- protocol ---------------------------------------------------------------------------------------------

def test_implements_the_microscope_and_ground_truth_protocols():
    m = _sim()
    assert isinstance(m, Microscope)
    assert isinstance(m, GroundTruth)
    assert isinstance(m.limits, SafetyLimits)
    pos = m.true_adatom_positions_nm()
    assert pos.shape == (1, 2)
    rec = m.lateral_manipulation(pos[0], pos[0] + [0.5, 0.0], 10.0, 6.0)
    assert isinstance(rec, Manipulation)
    assert isinstance(m.scan(REGION, 500.0), Scan)


def test_limits_default_to_the_species_preset_and_can_be_overridden():
    for key, sp in SPECIES_PRESETS.items():
        assert _sim(species=key).limits == sp.limits
    custom = SafetyLimits(max_travel_nm=1.0)
    assert _sim(limits=custom).limits is custom


@pytest.mark.parametrize("kw, name, allowed", [
    ({"tip": "tip9"}, "tip9", sorted(TIP_PRESETS)),
    ({"species": "gold"}, "gold", sorted(SPECIES_PRESETS)),
])
def test_unknown_names_raise_naming_the_name_and_the_allowed_ones(kw, name, allowed):
    with pytest.raises(ValueError) as info:
        _sim(**kw)
    msg = str(info.value)
    assert name in msg
    for ok in allowed:
        assert ok in msg


def test_invalid_constructor_arguments():
    with pytest.raises(ValueError, match="tip_speed_nm_per_s"):
        _sim(tip_speed_nm_per_s=0.0)
    with pytest.raises(ValueError, match="finite"):
        _sim(adatoms_nm=[[0.0, math.nan]])


# -- safety: refused commands change nothing --------------------------------------------------------------

@pytest.mark.parametrize("cmd", [
    ((0, 0), (1, 0), 50.0, 6.0),  # bias above the ag limits
    ((0, 0), (1, 0), 10.0, 30.0),  # conductance above
    ((0, 0), (6, 0), 10.0, 6.0),  # travel too long
    ((0, 0), (1, math.nan), 10.0, 6.0),
    ((5000, 0), (5001, 0), 10.0, 6.0),  # outside the frame
])
def test_refused_manipulation_changes_nothing(cmd):
    m, twin = _sim(seed=3), _sim(seed=3)
    before = _state(m)
    with pytest.raises(SafetyError):
        m.lateral_manipulation(*cmd)
    _assert_same_state(_state(m), before)
    # And the next allowed command behaves exactly as on a twin that never saw the refused one.
    p = m.true_adatom_positions_nm()[0]
    r1 = m.lateral_manipulation(p, p + [0.8, 0.2], 10.0, 6.0)
    r2 = twin.lateral_manipulation(p, p + [0.8, 0.2], 10.0, 6.0)
    np.testing.assert_array_equal(r1.current_A, r2.current_A)
    np.testing.assert_array_equal(m.true_adatom_positions_nm(), twin.true_adatom_positions_nm())


@pytest.mark.parametrize("region, bias", [
    (REGION, 1.0),  # scan bias below the limit
    (ScanRegion((0.0, 0.0), 500.0, 64), 500.0),  # frame larger than max_scan_size_nm
    (ScanRegion((999.0, 0.0), 7.0, 64), 500.0),  # frame leaves the allowed area
])
def test_refused_scan_changes_nothing(region, bias):
    m = _sim(seed=4)
    before = _state(m)
    with pytest.raises(SafetyError):
        m.scan(region, bias)
    _assert_same_state(_state(m), before)


def test_damage_combination_refused_in_the_high_bias_regime():
    m = _sim(species="co_highbias")
    before = _state(m)
    with pytest.raises(SafetyError, match="damage"):
        m.lateral_manipulation((0, 0), (1, 0), 600.0, 0.15)
    _assert_same_state(_state(m), before)
    m.lateral_manipulation((0, 0), (1, 0), 2500.0, 0.016)  # the regime's own range is fine
    assert m.n_manipulations == 1


# -- scans ------------------------------------------------------------------------------------------------

def test_scan_returns_forward_and_backward_images_and_advances_the_clock():
    m = _sim(seed=5, drift_nm_per_h=0.0)
    atom = m.true_adatom_positions_nm()[0]
    region = ScanRegion(tuple(atom), 7.0, 64)
    t0 = m.time_s
    s = m.scan(region, 500.0)
    assert s.forward_nm.shape == (64, 64) and s.backward_nm.shape == (64, 64)
    assert s.region == region and s.bias_mV == 500.0 and s.time_s == t0
    assert m.time_s > t0 and m.time_s == pytest.approx(t0 + s.metadata["scan_time_s"])
    assert m.n_scans == 1
    assert not np.array_equal(s.forward_nm, s.backward_nm)  # independent noise
    # The adatom is the highest feature, where it truly is (within a pixel or two).
    xs, ys = region.pixel_centers_nm()
    r, c = np.unravel_index(np.argmax(s.forward_nm), s.forward_nm.shape)
    assert np.hypot(xs[c] - atom[0], ys[r] - atom[1]) < 3 * region.pixel_nm
    # Default scan bias comes from the species preset.
    assert m.scan(region).bias_mV == m.species.scan_bias_mV


# -- manipulation records ---------------------------------------------------------------------------------

def test_manipulation_record_is_consistent():
    m = _sim(seed=6, tip_speed_nm_per_s=2.0)
    p = m.true_adatom_positions_nm()[0]
    end = p + [1.2, -0.5]
    t0 = m.time_s
    rec = m.lateral_manipulation(p, end, -10.0, 6.0)
    travel = float(np.hypot(1.2, -0.5))
    n = samples_for_travel(travel)
    for arr in (rec.current_A, rec.tip_x_nm, rec.tip_y_nm, rec.tip_z_nm, rec.time_s):
        assert arr.shape == (n,)
    assert (rec.tip_x_nm[0], rec.tip_y_nm[0]) == pytest.approx(tuple(p))
    assert (rec.tip_x_nm[-1], rec.tip_y_nm[-1]) == pytest.approx(tuple(end))
    assert rec.time_s[-1] == pytest.approx(travel / 2.0)
    assert m.time_s - t0 >= travel / 2.0
    assert np.median(rec.current_A) == pytest.approx(10e-3 * 6e-6, rel=0.05)  # I₀ = |V|·G
    assert rec.metadata["moved_index"] in (0, None)
    np.testing.assert_array_equal(rec.metadata["true_after_nm"], m.true_adatom_positions_nm())


def test_adatoms_are_always_on_sites():
    m = _sim(seed=7, tip="tip3")
    m.deposit_random(4, (-2, -2), (2, 2))
    rng = np.random.default_rng(0)
    for _ in range(40):
        pos = m.true_adatom_positions_nm()
        p = pos[rng.integers(len(pos))]
        m.lateral_manipulation(p, p + rng.uniform(-1.5, 1.5, 2), 10.0, 6.0)
        pos = m.true_adatom_positions_nm()
        sites = np.array([m.true_nearest_site_nm(q) for q in pos])
        np.testing.assert_allclose(pos, sites, atol=1e-9)


# -- determinism ------------------------------------------------------------------------------------------

def _session(seed):
    m = SimulatedMicroscope("ag", "tip1", seed=seed)
    out = [m.scan(REGION, 500.0).forward_nm]
    for k in range(5):
        p = m.true_adatom_positions_nm()[0]
        out.append(m.lateral_manipulation(p, p + [0.6, 0.1 * k], 10.0, 6.0).current_A)
        out.append(m.true_adatom_positions_nm())
    out.append(m.scan(REGION, 500.0).backward_nm)
    return out, m


def test_seeded_microscopes_are_deterministic():
    a, ma = _session(11)
    b, mb = _session(11)
    c, _ = _session(12)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert ma.lattice == mb.lattice and ma.time_s == mb.time_s
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_reseeding_repeats_the_physics():
    m = _sim(seed=1, drift_nm_per_h=0.0, tip="tip3")
    p = m.true_adatom_positions_nm().copy()
    m.seed(99)
    r1 = m.lateral_manipulation(p[0], p[0] + [1.0, 0.0], 10.0, 6.0)
    after = m.true_adatom_positions_nm().copy()
    m.place_adatoms(p)
    m.seed(99)
    r2 = m.lateral_manipulation(p[0], p[0] + [1.0, 0.0], 10.0, 6.0)
    np.testing.assert_array_equal(r1.current_A, r2.current_A)
    np.testing.assert_array_equal(after, m.true_adatom_positions_nm())


def test_restart_gives_the_same_episode_for_the_same_seed():
    m = _sim(seed=16)
    p0 = m.true_adatom_positions_nm().copy()
    lattice, drift = m.lattice, m.drift_nm_per_s.copy()
    runs = []
    for _ in range(2):
        m.restart(5)
        np.testing.assert_array_equal(m.true_adatom_positions_nm(), p0)
        assert m.time_s == 0.0 and m.tip == TIP_PRESETS["tip1"] and m.tip_history == [(0.0, "tip1")]
        rec = m.lateral_manipulation(p0[0], p0[0] + [0.9, 0.2], 10.0, 6.0)
        m.set_tip("tip2")
        runs.append((rec.current_A, m.true_adatom_positions_nm().copy(), m.scan(REGION, 500.0).forward_nm))
    for x, y in zip(*runs):
        np.testing.assert_array_equal(x, y)
    assert m.lattice == lattice  # the sample is the same one
    np.testing.assert_array_equal(m.drift_nm_per_s, drift)


def test_restart_resets_the_counters():
    m = _sim(seed=17)
    p = m.true_adatom_positions_nm()[0]
    m.lateral_manipulation(p, p + [0.5, 0.0], 10.0, 6.0)
    m.scan(REGION, 500.0)
    m.restart(0)
    assert (m.n_manipulations, m.n_scans) == (0, 0)


# -- tip conditions ---------------------------------------------------------------------------------------

def test_set_tip_changes_the_condition_and_records_history():
    m = _sim(seed=2)
    assert m.tip == TIP_PRESETS["tip1"] and m.tip_history == [(0.0, "tip1")]
    m.scan(REGION, 500.0)
    t = m.time_s
    m.set_tip("tip3")
    assert m.tip == TIP_PRESETS["tip3"]
    assert m.tip_history[-1] == (t, "tip3")
    m.set_tip("random")
    assert m.tip.name == "random" and m.tip_history[-1][1] == "random"
    assert len(m.tip_history) == 3
    with pytest.raises(ValueError, match="tip7"):
        m.set_tip("tip7")
    assert len(m.tip_history) == 3
    custom = replace(TIP_PRESETS["tip2"], name="mine")
    m.set_tip(custom)
    assert m.tip is custom and m.tip_history[-1][1] == "mine"


def test_random_tip_is_drawn_from_the_seed():
    a, b = _sim(tip="random", seed=8), _sim(tip="random", seed=8)
    assert a.tip == b.tip and a.tip.name == "random"
    assert 0.7 <= a.tip.g50_uA_per_V <= 8.0


# -- adatoms ----------------------------------------------------------------------------------------------

def test_deposit_random_places_n_adatoms_apart_on_sites():
    m = _sim(seed=9)
    lo, hi = np.array([-3.0, -2.0]), np.array([3.0, 2.0])
    pos = m.deposit_random(10, lo, hi)
    assert pos.shape == (10, 2)
    np.testing.assert_array_equal(pos, m.true_adatom_positions_nm())
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 1.5 * A - 1e-9
    assert np.all(pos >= lo - A / math.sqrt(3)) and np.all(pos <= hi + A / math.sqrt(3))
    np.testing.assert_allclose(pos, [m.true_nearest_site_nm(p) for p in pos], atol=1e-9)
    assert np.all(m.lattice.site_kind(pos - m.drift_offset_nm) != -1)


def test_deposit_random_refuses_the_impossible():
    m = _sim(seed=10)
    with pytest.raises(ValueError, match="cannot place"):
        # Every point of a 10 pm box snaps within a/√3 of it: two sites 1.5a apart cannot both be reached.
        m.deposit_random(2, (0, 0), (0.01, 0.01))


def test_place_adatoms_snaps_onto_sites():
    lat = Lattice(orientation_rad=0.3, offset_nm=(0.1, 0.0))
    m = _sim(lattice=lat, drift_nm_per_h=0.0)
    m.place_adatoms([[0.03, 0.04], [1.0, 1.0]])
    pos = m.true_adatom_positions_nm()
    np.testing.assert_allclose(pos, lat.nearest_site(np.array([[0.03, 0.04], [1.0, 1.0]]))[0])
    assert m.lattice is lat


# -- drift ------------------------------------------------------------------------------------------------

def test_true_positions_drift_at_the_drift_speed():
    m = _sim(seed=12, drift_nm_per_h=0.9)
    assert np.linalg.norm(m.drift_nm_per_s) * 3600 == pytest.approx(0.9)
    p0, t0 = m.true_adatom_positions_nm().copy(), m.time_s
    m.scan(REGION, 500.0)
    m.scan(REGION, 500.0)
    dt = m.time_s - t0
    assert dt > 0
    np.testing.assert_allclose(m.true_adatom_positions_nm() - p0, (m.drift_nm_per_s * dt)[None], atol=1e-12)
    # A manipulation far from the adatom moves it only by drift, too.
    p1, t1 = m.true_adatom_positions_nm().copy(), m.time_s
    m.lateral_manipulation(p1[0] + [3.0, 3.0], p1[0] + [3.5, 3.0], 10.0, 6.0)
    np.testing.assert_allclose(m.true_adatom_positions_nm() - p1, (m.drift_nm_per_s * (m.time_s - t1))[None],
                               atol=1e-12)


def test_default_drift_is_0_1_to_1_nm_per_hour():
    for seed in range(10):
        v = np.linalg.norm(_sim(seed=seed).drift_nm_per_s) * 3600
        assert 0.1 <= v <= 1.0


def test_commands_follow_the_drifting_sample():
    """After an hour at 1 nm/h the adatom is 1 nm from where it was; commands aimed at the old place miss."""
    hit, miss = _sim(seed=13, drift_nm_per_h=1.0), _sim(seed=13, drift_nm_per_h=1.0)
    old = hit.true_adatom_positions_nm()[0].copy()
    for m in (hit, miss):
        m.time_s = 3600.0
    now = hit.true_adatom_positions_nm()[0]
    assert np.linalg.norm(now - old) == pytest.approx(1.0)
    r_hit = hit.lateral_manipulation(now, now + [0.6, 0.0], 10.0, 6.0)
    r_miss = miss.lateral_manipulation(old, old + [0.6, 0.0], 10.0, 6.0)
    assert r_hit.metadata["moved_index"] == 0
    assert r_miss.metadata["moved_index"] is None


# -- hazards ----------------------------------------------------------------------------------------------

def test_without_hazards_a_pick_up_leaves_the_adatom_where_the_chain_left_it():
    for seed in range(5):
        after = []
        for rate in (0.0, 1.0):  # pick-up never / always (rate × (G/6)^4 at G = 6)
            m = _sim(seed=seed, tip="tip2", lattice=Lattice(), drift_nm_per_h=0.0, hazards=False,
                     constants=PhysicsConstants(pickup_rate=rate))
            p = m.true_adatom_positions_nm()[0]
            rec = m.lateral_manipulation(p, p + [1.0, 0.3], 10.0, 6.0)
            after.append(m.true_adatom_positions_nm()[0])
        assert "picked_up_ignored" in rec.metadata["events"]
        np.testing.assert_array_equal(after[0], after[1])


def test_without_hazards_the_tip_never_changes():
    m = _sim(seed=14, hazards=False, constants=PhysicsConstants(tip_change_rate=1.0))
    p = m.true_adatom_positions_nm()[0]
    for _ in range(5):
        m.lateral_manipulation(p, p + [0.5, 0.0], 10.0, 6.0)
    assert m.tip == TIP_PRESETS["tip1"] and len(m.tip_history) == 1


def test_with_hazards_a_tip_change_perturbs_the_tip():
    m = _sim(seed=15, constants=PhysicsConstants(tip_change_rate=1e6))
    p = m.true_adatom_positions_nm()[0]
    m.lateral_manipulation(p, p + [0.5, 0.0], 10.0, 6.0)
    assert m.tip != TIP_PRESETS["tip1"]


# -- close ------------------------------------------------------------------------------------------------

def test_close_then_commands_raise():
    m = _sim()
    m.close()
    m.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        m.scan(REGION, 500.0)
    with pytest.raises(RuntimeError, match="closed"):
        m.lateral_manipulation((0, 0), (0.5, 0), 10.0, 6.0)


def test_repr_mentions_species_and_tip():
    r = repr(_sim(species="co_close", tip="tip2"))
    assert "co_close" in r and "tip2" in r
