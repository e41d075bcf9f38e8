"""The Createc driver against the scripted fake COM object: exact ordered calls and values, conversions,
errors, and the ``.dat`` reader."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import threading
import zlib

import numpy as np
import pytest

from atomlib.drivers.commissioning_record import CommissioningError
from atomlib.drivers.createc import FRAME_PARAMS, CreatecError, CreatecMicroscope
from atomlib.drivers.createc_dat import DAC_VOLT_PER_COUNT, DatFormatError, read_dat, write_dat
from atomlib.instrument import SafetyError, SafetyLimits, ScanRegion, bias_ramp_mV
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.twins.createc_com import FakeCOMError, FakeCreatecCOM

# GainX 10 and Xpiezoconst 20 Å/V make one DAC count 10/2**19 · 10 · 20 = 0.003814697265625 Å (exact),
# so frame sizes and pixel positions below are exact.
A_PER_DAC = DAC_VOLT_PER_COUNT * 10.0 * 20.0
FRAME_READS = [("getparam", (name,)) for name in FRAME_PARAMS]
# A 6.25 nm, 128 px frame centred on (0, 0): Delta X 128 counts, pixel pitch 0.048828125 nm,
# first line at y = −3.125 nm.
CENTRED = {"Delta X [Dac]": 128, "OffsetY": 64 * 128, "OffsetX": 0.0}


def _same(calls, expected) -> None:
    """Assert two (name, args) lists agree exactly (floats to 1e-12 relative), with a readable diff."""
    assert [c[0] for c in calls] == [e[0] for e in expected], "\n".join(
        f"{a!r:60} {b!r}" for a, b in zip(calls + [None] * len(expected), expected + [None] * len(calls))
    )
    for got, want in zip(calls, expected):
        assert len(got[1]) == len(want[1]), (got, want)
        for g, w in zip(got[1], want[1]):
            if isinstance(w, float):
                assert isinstance(g, (int, float)) and math.isclose(g, w, rel_tol=1e-12, abs_tol=1e-12), (
                    got,
                    want,
                )
            else:
                assert g == w and type(g) is type(w), (got, want)


def _ramp_calls(values, ms=10):
    out = []
    for v in values:
        out += [("setparam", ("Biasvolt.[mV]", float(v))), ("waitms", (ms,))]
    return out


@pytest.fixture
def fake():
    sim = SimulatedMicroscope(tip="tip2", seed=1, hazards=False, drift_nm_per_h=0.0)
    return FakeCreatecCOM(sim, params=dict(CENTRED))


def _driver(fake, **kw):
    kw.setdefault("ramp_steps_per_decade", 2)
    kw.setdefault("poll_interval_s", 0.0)
    d = CreatecMicroscope(fake, **kw)
    assert fake.calls == [("stmready", ())]
    fake.calls.clear()
    return d


# -- bias ramps ----------------------------------------------------------------------------------------------


def test_bias_ramp_is_log_spaced_and_ends_exactly():
    r = bias_ramp_mV(500.0, 10.0, 10)
    assert r[-1] == 10.0 and len(r) == 17  # log10(50) = 1.7 decades at 10 steps per decade
    seq = [500.0] + r
    ratios = [a / b for a, b in zip(seq, seq[1:])]
    assert max(ratios) <= 10**0.1 + 1e-12 and min(ratios) > 1
    assert bias_ramp_mV(500.0, 10.0, 2) == pytest.approx(
        [188.0301546543197, 70.71067811865476, 26.591479484724942, 10.0]
    )
    assert bias_ramp_mV(10.0, 500.0, 2)[-1] == 500.0
    assert bias_ramp_mV(7.0, 7.0) == []


def test_bias_ramp_crosses_zero_in_one_small_step():
    r = bias_ramp_mV(500.0, -10.0, 10)
    assert r[-1] == -10.0
    seq = [500.0] + r
    flips = [(a, b) for a, b in zip(seq, seq[1:]) if (a > 0) != (b > 0)]
    assert flips == [(1.0, -1.0)]
    same_sign = [(a, b) for a, b in zip(seq, seq[1:]) if (a > 0) == (b > 0)]
    assert all(max(a / b, b / a) <= 10**0.1 + 1e-12 for a, b in same_sign)


@pytest.mark.parametrize("args", [(0.0, 10.0), (10.0, 0.0), (math.nan, 10.0), (10.0, math.inf)])
def test_bias_ramp_refuses_zero_and_non_finite(args):
    with pytest.raises(ValueError, match="non-zero"):
        bias_ramp_mV(*args)


# -- exact call sequences ------------------------------------------------------------------------------------


def test_scan_exact_calls_and_units(fake):
    fake.params["Biasvolt.[mV]"] = 100.0
    d = _driver(fake)
    scan = d.scan(ScanRegion((1.0, -0.5), 6.25, 64), 500.0)
    # 62.5 Å / (64 px · A_PER_DAC) = 256 counts per pixel, pitch 0.09765625 nm. Pixel (i, j) lies at the first
    # line's low-x end + (i, j) · pitch, so the first line's centre is half a pixel off the region's edge:
    # x = 1.0 + pitch/2 = 1.048828125 nm, y = −0.5 − 3.125 + pitch/2 = −3.576171875 nm; setxyoffvolt takes
    # piezo volts: 10.48828125 Å / 20 Å/V = 0.5244140625 V, −35.76171875 Å / 20 Å/V = −1.7880859375 V.
    expected = (
        [("getparam", ("GainX",)), ("getparam", ("Xpiezoconst",)), ("getparam", ("Biasvolt.[mV]",))]
        + _ramp_calls([100.0 * 5**0.5, 500.0])
        + [("setparam", ("Num.X", 64)), ("setparam", ("Num.Y", 64)), ("setparam", ("Delta X [Dac]", 256))]
        + FRAME_READS
        + [("setxyoffvolt", (0.5244140625, -1.7880859375))]
        + FRAME_READS
        + [
            ("scanstart", ()),
            ("getparam", ("Sec/Image:",)),
            ("scanstatus", ()),
            ("scanstatus", ()),
            ("scanstatus", ()),  # 2, 2, then 0: done
            ("scandata", (1, 4)),
            ("scandata", (257, 4)),
        ]
    )
    _same(fake.calls, expected)
    # The offset DACs are quantised: −round(0.5244140625 V / (u · GainX)) = −round(2749.44) = −2749 counts.
    assert fake.params["OffsetX"] == -2749.0 and fake.params["OffsetY"] == 9375.0
    assert scan.region.pixels == 64 and scan.region.size_nm == pytest.approx(6.25, abs=1e-12)
    half_pitch = 6.25 / 64 / 2
    assert scan.region.center_nm == pytest.approx(
        (2749 * A_PER_DAC / 10 - half_pitch, -9375 * A_PER_DAC / 10 + 3.125 - half_pitch), abs=1e-12
    )
    assert (
        abs(scan.region.center_nm[0] - 1.0) < A_PER_DAC / 10
        and abs(scan.region.center_nm[1] + 0.5) < A_PER_DAC / 10
    )
    # Images in nm, orientation unchanged (row 0 = first line = low y), exactly what the instrument rendered.
    np.testing.assert_array_equal(scan.forward_nm, fake.last_scan.forward_nm)
    np.testing.assert_array_equal(scan.backward_nm, fake.last_scan.backward_nm)
    assert scan.bias_mV == 500.0 and scan.metadata["delta_x_dac"] == 256
    assert fake.last_scan.region == scan.region


@pytest.mark.parametrize("latmangain, latmanlgi", [(8.0, 6_000.0), (9.0, 60_000.0), (10.0, 600_000.0)])
def test_manipulation_exact_calls_and_units(fake, latmangain, latmanlgi):
    fake.params["Latmangain"] = latmangain
    d = _driver(fake)
    m = d.lateral_manipulation((0.0, 0.0), (1.0, 0.5), 10.0, 6.0)
    # Pixel origin (−3.125, −3.125) nm, pitch 0.048828125 nm: (0, 0) → (64, 64);
    # (1.0, 0.5) → (84.48, 74.24) → (84, 74).
    # Latmanlgi = I_pA · 1e-9 · 10**Latmangain with I = 10 mV · 6 µA/V = 60 nA = 60 000 pA.
    down = [188.0301546543197, 70.71067811865476, 26.591479484724942, 10.0]
    up = [26.591479484724942, 70.71067811865476, 188.0301546543197, 500.0]
    expected = (
        FRAME_READS
        + [("getparam", ("Biasvolt.[mV]",))]
        + _ramp_calls(down)
        + [
            ("getparam", ("Latmangain",)),
            ("setparam", ("LatmanVolt", 10.0)),
            ("setparam", ("Latmanlgi", latmanlgi)),
            ("latmanip", (64, 64, 84, 74)),
            ("latmandata", (0, 0)),
            ("latmandata", (1, 4)),
            ("latmandata", (2, 4)),
            ("latmandata", (3, 3)),
            ("latmandata", (15, 4)),
            ("getparam", ("Biasvolt.[mV]",)),
        ]
        + _ramp_calls(up)
    )
    _same(fake.calls, expected)
    truth = fake.last_manipulation
    # The instrument got the whole-pixel end points; the record is in A, nm (instrument frame) and s.
    np.testing.assert_allclose(truth.start_nm, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(
        truth.end_nm, [-3.125 + 84 * 0.048828125, -3.125 + 74 * 0.048828125], atol=1e-12
    )
    assert truth.bias_mV == 10.0 and truth.conductance_uA_per_V == pytest.approx(6.0, rel=1e-12)
    np.testing.assert_array_equal(m.current_A, truth.current_A)
    assert 40e-9 < np.median(m.current_A) < 80e-9  # amperes, around |V|·G = 60 nA
    np.testing.assert_allclose(m.tip_x_nm, truth.tip_x_nm, atol=1e-12)
    np.testing.assert_allclose(m.tip_y_nm, truth.tip_y_nm, atol=1e-12)
    np.testing.assert_allclose(m.time_s, truth.time_s, atol=1e-12)
    assert m.metadata["pixels"] == [[64, 64], [84, 74]] and not m.metadata["frame_moved"]
    assert fake.params["Biasvolt.[mV]"] == 500.0  # back at the imaging bias


def test_negative_bias_sends_negative_latmanvolt_and_positive_current(fake):
    d = _driver(fake)
    d.lateral_manipulation((0.0, 0.0), (0.5, 0.0), -10.0, 6.0)
    sets = {c[1][0]: c[1][1] for c in fake.calls if c[0] == "setparam" and c[1][0].startswith("Latman")}
    assert sets == {"LatmanVolt": -10.0, "Latmanlgi": pytest.approx(60_000.0)}
    biases = [c[1][1] for c in fake.calls if c[0] == "setparam" and c[1][0] == "Biasvolt.[mV]"]
    assert biases[-1] == 500.0 and -10.0 in biases
    assert fake.last_manipulation.bias_mV == -10.0


def test_tip_form_exact_calls_and_units(fake):
    d = _driver(fake)
    sent = d.tip_form((0.5, -0.25), 0.3)
    # (0.5 + 3.125) / 0.048828125 = 74.24 → 74; (−0.25 + 3.125) / 0.048828125 = 58.88 → 59;
    # TipForm_Z = +1000 · 3 Å / 2 Å/V = +1500, a positive Z approach (the paper's set_Z_approach), then back.
    _same(
        fake.calls,
        FRAME_READS
        + [
            ("getparam", ("Zpiezoconst",)),
            ("getparam", ("TipForm_Z",)),
            ("setparam", ("TipForm_Z", 1500.0)),
            ("btn_tipform", (74, 59)),
            ("waitms", (100,)),
            ("setparam", ("TipForm_Z", 0.0)),
        ],
    )
    assert sent["pixels"] == [74, 59] and sent["TipForm_Z"] == 1500.0 and fake.params["TipForm_Z"] == 0.0


def test_tip_form_approaches_the_sample_and_changes_the_tip():
    sim = SimulatedMicroscope(tip="tip2", seed=1, hazards=False, drift_nm_per_h=0.0)
    fake = FakeCreatecCOM(sim, params=dict(CENTRED, TipForm_Z=10000.0))  # 20 Å, the paper's resting value
    d = _driver(fake)
    n = len(sim.tip_history)
    d.tip_form((0.0, 0.0), 5.5)  # 55 Å: the deepest approach of the paper's code is allowed by default
    assert len(sim.tip_history) == n + 1  # a positive approach reached the sample and reshaped the tip
    assert fake.params["TipForm_Z"] == 10000.0  # back to what it was


def test_tip_form_restores_tipform_z_when_btn_tipform_fails(fake):
    d = _driver(fake)

    def broken(*args):
        raise FakeCOMError("btn_tipform failed")

    fake.btn_tipform = broken
    with pytest.raises(FakeCOMError):
        d.tip_form((0.0, 0.0), 2.0)
    assert fake.calls[-1] == ("setparam", ("TipForm_Z", 0.0))


@pytest.mark.parametrize("approach", [0.0, -0.1, 5.6, math.nan])
def test_tip_form_refuses_bad_approaches_before_sending(fake, approach):
    d = _driver(fake)
    with pytest.raises(SafetyError, match=r"approach .* nm is outside the allowed range \(0, 5.5\] nm"):
        d.tip_form((0.0, 0.0), approach)
    assert fake.calls == []


def test_tip_form_approach_ceiling_is_a_safety_limit(fake):
    d = _driver(fake, limits=SafetyLimits(max_tip_form_approach_nm=0.5))
    with pytest.raises(SafetyError, match=r"\(0, 0.5\] nm"):
        d.tip_form((0.0, 0.0), 0.6)
    assert fake.calls == []
    with pytest.raises(SafetyError, match="max_tip_form_approach_nm"):
        SafetyLimits(max_tip_form_approach_nm=0.0)


def test_tip_form_refuses_points_outside_the_frame(fake):
    d = _driver(fake, limits=SafetyLimits(frame_half_width_nm=10.0))
    with pytest.raises(SafetyError, match="tip-forming point"):
        d.tip_form((11.0, 0.0), 0.2)
    assert fake.calls == []


def test_an_adatom_imaged_at_pixel_i_is_dragged_from_pixel_i():
    # One pixel convention for images and latmanip: an adatom imaged at pixel (i, j) is dragged from latmanip
    # pixel (i, j), where the twin sampled that image pixel (before, the drag started from pixel i + ½, which
    # rounded to pixel i + 1 about half the time).
    pitch = 6.25 / 128
    for atom_px in [(21, 33), (22, 34), (41, 90), (96, 17)]:
        sim = SimulatedMicroscope(tip="tip2", seed=1, hazards=False, drift_nm_per_h=0.0, adatoms_nm=[[0.1, 0.4]])
        atom = sim.true_adatom_positions_nm()[0]
        centre = atom - (np.array(atom_px) + 0.5) * pitch + 6.25 / 2  # the adatom at pixel centre (i, j)
        fake = FakeCreatecCOM(sim, params=dict(CENTRED))
        d = _driver(fake)
        scan = d.scan(ScanRegion(tuple(centre), 6.25, 128), 500.0)
        j, i = np.unravel_index(np.argmax(scan.forward_nm), scan.forward_nm.shape)
        assert abs(i - atom_px[0]) <= 1 and abs(j - atom_px[1]) <= 1  # the image shows the adatom there
        xs, ys = scan.region.pixel_centers_nm()
        fake.calls.clear()
        d.lateral_manipulation((xs[i], ys[j]), (xs[i] + 0.5, ys[j]), 10.0, 6.0)
        sent = [c[1] for c in fake.calls if c[0] == "latmanip"]
        assert sent[0][:2] == (i, j), (sent, (i, j))
        twin_xs, twin_ys = fake.last_scan.region.pixel_centers_nm()  # where the twin sampled pixel (i, j)
        np.testing.assert_allclose(fake.last_manipulation.start_nm, [twin_xs[i], twin_ys[j]], atol=pitch / 4)


def test_image_and_latmanip_pixels_coincide_in_the_twin(fake):
    d = _driver(fake)
    scan = d.scan(ScanRegion((0.3, -0.2), 6.25, 64), 500.0)
    xs, ys = fake.last_scan.region.pixel_centers_nm()
    for i in (0, 1, 17, 63):
        np.testing.assert_allclose(fake.pixel_to_nm(i, i), [xs[i], ys[i]], atol=1e-12)
    assert scan.region == fake.last_scan.region


@pytest.mark.parametrize("end", [(0.0, 0.0), (0.02, -0.02)])
def test_a_drag_within_one_pixel_is_skipped_and_reported(fake, end):
    d = _driver(fake)
    m = d.lateral_manipulation((0.0, 0.0), end, 10.0, 6.0)
    # (0.02, −0.02) nm is (64.41, 63.59) px: both ends round to pixel (64, 64); nothing but reads is sent.
    assert fake.calls == FRAME_READS
    assert "latmanip not sent" in m.metadata["skipped"] and m.metadata["pixels"] == [[64, 64], [64, 64]]
    assert m.current_A.shape == (0,) and m.time_s.shape == (0,)
    assert fake.last_manipulation is None and fake.params["Biasvolt.[mV]"] == 500.0


def test_manipulation_outside_the_present_frame_moves_the_frame_first(fake):
    d = _driver(fake)
    m = d.lateral_manipulation((2.5, 0.0), (4.5, 0.5), 10.0, 6.0)
    names = [c[0] for c in fake.calls]
    assert names.index("setxyoffvolt") < names.index("setparam") < names.index("latmanip")
    assert m.metadata["frame_moved"]
    px = m.metadata["pixels"]
    assert all(0 <= v <= 127 for p in px for v in p)
    np.testing.assert_allclose(fake.last_manipulation.end_nm, [4.5, 0.5], atol=0.05)


def test_path_longer_than_the_frame_is_refused_before_anything_moves():
    # Delta X 32 counts: a 1.5625 nm frame, too small for a 2 nm drag.
    fake = FakeCreatecCOM(SimulatedMicroscope(seed=0), params={"Delta X [Dac]": 32, "OffsetY": 64 * 32})
    d = _driver(fake)
    with pytest.raises(CreatecError, match="do not fit"):
        d.lateral_manipulation((0.0, 0.0), (2.0, 0.0), 10.0, 6.0)
    assert fake.calls == FRAME_READS  # only reads


def test_whole_pixel_rounding_is_checked_against_the_limits(fake):
    # (0, 0) → (1.015, 0) is 1.015 nm, allowed; whole pixels send (64, 64) → (85, 64): x = 1.0254 nm, too far.
    d = _driver(fake, limits=SafetyLimits(max_travel_nm=1.02))
    with pytest.raises(SafetyError, match="tip travel 1.025 nm exceeds max_travel_nm=1.02"):
        d.lateral_manipulation((0.0, 0.0), (1.015, 0.0), 10.0, 6.0)
    assert fake.calls == FRAME_READS  # refused before anything was set


def test_offset_readback_mismatch_is_a_clear_error():
    class NoSignInversion(FakeCreatecCOM):
        def setxyoffvolt(self, vx, vy):
            super().setxyoffvolt(vx, vy)
            self.params["OffsetX"] = -self.params["OffsetX"]  # an instrument with the other convention

    fake = NoSignInversion(SimulatedMicroscope(seed=0), params=dict(CENTRED))
    d = _driver(fake)
    with pytest.raises(CreatecError, match="offset read-back mismatch"):
        d.scan(ScanRegion((1.0, 0.0), 6.25, 64), 500.0)
    assert "scanstart" not in [c[0] for c in fake.calls]


def test_safety_refusal_sends_nothing(fake):
    d = _driver(fake)
    with pytest.raises(SafetyError, match="bias"):
        d.lateral_manipulation((0, 0), (1, 0), 50.0, 6.0)
    with pytest.raises(SafetyError, match="tip travel"):
        d.lateral_manipulation((0, 0), (4.5, 0), 10.0, 6.0)
    with pytest.raises(SafetyError, match="scan bias"):
        d.scan(ScanRegion((0.0, 0.0), 6.25, 64), 5000.0)
    with pytest.raises(SafetyError, match="scan size"):
        d.scan(ScanRegion((0.0, 0.0), 500.0, 64), 500.0)
    assert fake.calls == []


def test_scan_that_never_starts_raises():
    fake = FakeCreatecCOM(SimulatedMicroscope(seed=0), params=dict(CENTRED), scan_polls=0)
    d = _driver(fake, scan_start_grace_s=0.0)
    with pytest.raises(CreatecError, match="scanstatus"):
        d.scan(ScanRegion((0.0, 0.0), 6.25, 64), 500.0)


def test_bias_is_restored_when_latmanip_fails(fake):
    d = _driver(fake)
    fake.params["LatmanVolt"] = 10.0

    def broken(*args):
        fake.calls.append(("latmanip", args))
        raise FakeCOMError("latmanip failed")

    fake.latmanip = broken
    with pytest.raises(FakeCOMError):
        d.lateral_manipulation((0, 0), (1, 0), 10.0, 6.0)
    assert fake.params["Biasvolt.[mV]"] == 500.0
    assert fake.calls[-2] == ("setparam", ("Biasvolt.[mV]", 500.0))


def test_inconsistent_latmandata_is_an_error(fake):
    d = _driver(fake)
    real = fake.latmandata
    fake.latmandata = lambda ch, unit: real(ch, unit)[:-1] if ch == 3 else real(ch, unit)
    with pytest.raises(CreatecError, match="latmandata channels have lengths"):
        d.lateral_manipulation((0, 0), (1, 0), 10.0, 6.0)


def test_latmandata_far_from_the_commanded_path_warns(fake):
    d = _driver(fake)
    real = fake.latmandata
    fake.latmandata = lambda ch, unit: tuple(np.asarray(real(ch, unit)) + 1.0) if ch == 1 else real(ch, unit)
    with pytest.warns(RuntimeWarning, match="X/Y convention"):
        d.lateral_manipulation((0, 0), (1, 0), 10.0, 6.0)


def test_calls_from_another_thread_are_refused(fake):
    d = _driver(fake)
    errors = []
    t = threading.Thread(target=lambda: errors.append(pytest.raises(CreatecError, d.bias_mV)))
    t.start()
    t.join()
    assert errors and "thread" in str(errors[0].value)


def test_non_numeric_parameter_is_a_clear_error(fake):
    d = _driver(fake)
    fake.getparam = lambda name: "n/a"
    with pytest.raises(CreatecError, match=r"getparam\('Biasvolt.\[mV\]'\) returned 'n/a'"):
        d.bias_mV()


def test_connect_without_pywin32_names_what_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "win32com", None)  # import fails like on Linux
    monkeypatch.setitem(sys.modules, "win32com.client", None)
    with pytest.raises(CreatecError, match="pywin32"):
        CreatecMicroscope.connect(commissioning=True)


def test_connect_without_a_commissioning_record_refuses_before_touching_com(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("connect() reached for the COM object without a record")

    monkeypatch.setattr("atomlib.drivers.createc.dispatch_stmafm", refuse)
    with pytest.raises(CommissioningError, match="without a commissioning record: run notebooks/commissioning"):
        CreatecMicroscope.connect()


def test_import_and_dry_run_do_not_touch_win32com():
    code = (
        "import sys; sys.modules['win32com'] = None; import atomlib.drivers.createc; "
        "from atomlib.backends import dry_run_log, open_backend; "
        "d = open_backend('createc', dry_run=True, seed=0); print(len(dry_run_log(d)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "1"  # stmready(), logged, not sent


# -- .dat files ----------------------------------------------------------------------------------------------


def _dat_bytes(header_lines, values, *, magic="[Paramco32]"):
    """A .dat file built by hand (not with write_dat): header text, NUL padding, zlib float32 LE data."""
    text = (magic + "\r\n" + "".join(f"{line}\r\n" for line in header_lines)).encode("cp1252")
    payload = struct.pack(f"<{len(values)}f", *values)
    return text.ljust(0x4000, b"\x00") + zlib.compress(payload)


def test_read_dat_layout_skip_first_value_channels_rows_columns(tmp_path):
    nx, ny, ch = 3, 2, 2
    values = [999.0] + [float(v) for v in range(ch * ny * nx)]
    blob = _dat_bytes(
        [
            "Num.X / Num.X=3",
            "Num.Y / Num.Y=2",
            "Channels / Channels=2",
            "Length x[A]=70,5",
            "Titel / Titel=Ag(111) – Å",
        ],
        values,
    )
    path = tmp_path / "a.dat"
    path.write_bytes(blob)
    img = read_dat(path)
    assert img.images.shape == (2, 2, 3) and img.images.dtype == np.float32
    np.testing.assert_array_equal(img.images[0], [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(img.images[1], [[6, 7, 8], [9, 10, 11]])
    assert img.param("Num.X") == "3" and img.param("Num.X / Num.X") == "3"
    assert img.length_x_nm == pytest.approx(7.05)
    assert img.param("Titel") == "Ag(111) – Å"  # cp1252 text
    with pytest.raises(KeyError, match="Offset"):
        img.param("OffsetX")


def test_read_dat_infers_channels_when_the_header_lacks_them():
    blob = _dat_bytes(["Num.X=2", "Num.Y=2"], [0.0] + [1.0] * 8)
    assert read_dat(data=blob).images.shape == (2, 2, 2)


def test_write_then_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    imgs = rng.normal(size=(2, 5, 7)).astype(np.float32)
    blob = write_dat(tmp_path / "b.dat", {"Length x[A]": 70.0, "Biasvolt.[mV]": 500.0}, imgs)
    img = read_dat(tmp_path / "b.dat")
    np.testing.assert_array_equal(img.images, imgs)
    assert img.number("Biasvolt.[mV]") == 500.0 and blob[:11] == b"[Paramco32]" and len(blob) > 0x4000


def test_fake_filesave_writes_a_readable_dat(fake, tmp_path):
    d = _driver(fake)
    scan = d.scan(ScanRegion((0.0, 0.0), 6.25, 64), 500.0)
    d.save_image(tmp_path / "scan.dat")
    img = read_dat(tmp_path / "scan.dat")
    assert img.images.shape == (2, 64, 64) and img.length_x_nm == pytest.approx(6.25)
    np.testing.assert_allclose(img.images[0], scan.forward_nm, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(img.images[1], scan.backward_nm, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda b: b[:1000], "shorter than the 16384-byte header"),
        (lambda b: b[: 0x4000 + 20], "truncated"),
        (lambda b: b[:0x4000] + b"\x00garbage-not-zlib" * 4, "not a valid zlib stream"),
        (lambda b: b"[Parameter]\r\n" + b[13:], "expected '\\[Paramco32\\]'"),
    ],
)
def test_read_dat_errors_for_truncated_and_corrupt_files(mutate, match):
    good = _dat_bytes(
        ["Num.X / Num.X=8", "Num.Y / Num.Y=8", "Channels / Channels=1"],
        list(np.random.default_rng(1).normal(size=65)),
    )
    assert read_dat(data=good).images.shape == (1, 8, 8)
    with pytest.raises(DatFormatError, match=match):
        read_dat(data=mutate(good))


def test_read_dat_errors_for_too_few_values_and_bad_dimensions():
    with pytest.raises(DatFormatError, match="1 \\+ 2 channels × 4 × 4 = 33 are needed"):
        read_dat(data=_dat_bytes(["Num.X=4", "Num.Y=4", "Channels=2"], [0.0] * 20))
    with pytest.raises(DatFormatError, match="no Num.Y"):
        read_dat(data=_dat_bytes(["Num.X=4"], [0.0] * 17))
    with pytest.raises(DatFormatError, match="not a positive integer"):
        read_dat(data=_dat_bytes(["Num.X=4.5", "Num.Y=4"], [0.0] * 17))
    with pytest.raises(DatFormatError, match="whole number of float32"):
        read_dat(
            data=b"[Paramco32]\r\nNum.X=1\r\nNum.Y=1\r\n".ljust(0x4000, b"\x00") + zlib.compress(b"12345")
        )
