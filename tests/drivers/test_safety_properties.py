"""Property tests: whatever the actions and SafetyLimits, no command outside the limits reaches the transport.

The checkers below replay what reached the transport (the fake COM object's call list, the Nanonis emulator's
received-command log) with their own state and their own unit conversions, independently of the drivers, and
check every actuating command: bias steps (log ramps, no jumps), manipulation bias / conductance / current /
travel / frame, scan frames and biases, tip-forming points and depths, and (Nanonis) that the bias and the
set-point never meet in the damaging high-bias/high-conductance corner. A refused command must have sent
nothing but reads. Dry runs must send nothing at all.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from atomlib.backends import dry_run_log, open_backend
from atomlib.drivers.createc import CreatecError, CreatecMicroscope
from atomlib.drivers.nanonis import NanonisClient, NanonisMicroscope
from atomlib.drivers.nanonis_wire import NanonisError
from atomlib.instrument import SafetyError, SafetyLimits, ScanRegion
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import get_species
from atomlib.sim.twins.createc_com import FakeCreatecCOM
from atomlib.sim.twins.nanonis_server import NanonisEmulator

SPD = 5  # ramp steps per decade used by the drivers under test
STEP = 10 ** (1 / SPD) * (1 + 1e-9)
FLIP_MV = 1.0
REL = 1e-6  # float32 on the Nanonis wire: values may differ from the checked ones by ~6e-8 relative
U = 10.0 / 2**19  # V per DAC count (HARDWARE.md)

# The simulator behind the stand-ins must never be the one that refuses: the driver's limits are under test.
OPEN = SafetyLimits(
    bias_mV=(0.0, 1e5),
    conductance_uA_per_V=(1e-9, 1e5),
    max_current_A=1.0,
    max_travel_nm=1e4,
    frame_half_width_nm=1e5,
    scan_bias_mV=(0.0, 1e6),
    max_scan_size_nm=1e5,
    damage_bias_mV=1e9,
    damage_conductance_uA_per_V=1e9,
)


@st.composite
def limits(draw):
    b_lo = draw(st.floats(0.5, 10.0))
    g_lo = draw(st.floats(0.05, 5.0))
    s_lo = draw(st.floats(10.0, 300.0))
    kw = dict(
        bias_mV=(b_lo, b_lo + draw(st.floats(0.5, 40.0))),
        conductance_uA_per_V=(g_lo, g_lo + draw(st.floats(0.1, 10.0))),
        max_current_A=draw(st.floats(5e-9, 3e-7)),
        max_travel_nm=draw(st.floats(0.3, 4.0)),
        frame_center_nm=(draw(st.floats(-2.0, 2.0)), draw(st.floats(-2.0, 2.0))),
        frame_half_width_nm=draw(st.floats(2.0, 20.0)),
        scan_bias_mV=(s_lo, s_lo + draw(st.floats(10.0, 2500.0))),
        max_scan_size_nm=draw(st.floats(3.0, 20.0)),
        damage_bias_mV=draw(st.floats(30.0, 1500.0)),
        damage_conductance_uA_per_V=draw(st.floats(1e-4, 2.0)),
        max_tip_form_approach_nm=draw(st.floats(0.2, 6.0)),
        max_tip_speed_nm_per_s=draw(st.floats(0.5, 3.0)),
    )
    try:
        return SafetyLimits(**kw)
    except SafetyError:
        assume(False)


def _around(lo: float, hi: float):
    """Mostly inside [lo, hi], sometimes up to 15 % beyond either end (where refusals must happen)."""
    return st.one_of(st.floats(lo, hi), st.floats(lo * 0.85, hi * 1.15))


def command_for(lim: SafetyLimits, scan_pixels=(16, 24), tip_form=True):
    """Commands drawn relative to the limits: mostly allowed, some just outside, some anywhere."""
    c = np.asarray(lim.frame_center_nm)
    half = min(lim.frame_half_width_nm, 5.0)
    sign = st.sampled_from([-1.0, 1.0])
    point = st.tuples(st.floats(-1.1, 1.1), st.floats(-1.1, 1.1)).map(
        lambda u: tuple(c + np.multiply(u, half))
    )
    manip = st.tuples(
        point,
        st.floats(0.0, lim.max_travel_nm * 1.1),
        st.floats(0.0, 2 * math.pi),
        st.tuples(sign, _around(*lim.bias_mV)).map(lambda t: t[0] * t[1]),
        _around(*lim.conductance_uA_per_V),
    ).map(lambda t: (t[0], (t[1] * math.cos(t[2]), t[1] * math.sin(t[2])), t[3], t[4]))
    size = st.floats(1.0, min(lim.max_scan_size_nm * 1.1, 25.0))
    scan = st.tuples(
        point,
        size,
        st.sampled_from(scan_pixels),
        st.tuples(sign, _around(*lim.scan_bias_mV)).map(lambda t: t[0] * t[1]),
    )
    wild_manip = st.tuples(
        st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
        st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
        st.floats(-60.0, 60.0),
        st.floats(0.0, 20.0),
    )
    tip = st.tuples(point, st.floats(-0.2, lim.max_tip_form_approach_nm * 1.15))
    kinds = [
        st.tuples(st.just("manipulate"), manip),
        st.tuples(st.just("manipulate"), wild_manip),
        st.tuples(st.just("scan"), scan),
    ]
    return st.one_of(*kinds, *([st.tuples(st.just("tip_form"), tip)] if tip_form else []))


EXPECTED_REFUSALS = (SafetyError, CreatecError, NanonisError, ValueError)


def _run(driver, cmd):
    """Run one command; returns the exception (an expected refusal) or None."""
    kind, a = cmd
    try:
        if kind == "manipulate":
            start, delta, v, g = a
            driver.lateral_manipulation(start, np.add(start, delta), v, g)
        elif kind == "scan":
            center, size, px, v = a
            driver.scan(ScanRegion(center, size, px), v)
        elif hasattr(driver, "tip_form"):
            driver.tip_form(*a)
    except EXPECTED_REFUSALS as exc:
        event(f"{kind}: refused ({type(exc).__name__})")
        return exc
    event(f"{kind}: sent")
    return None


def _in_frame(lim: SafetyLimits, p, tol_nm: float = 0.0) -> bool:
    return bool(
        np.all(np.abs(np.asarray(p) - np.asarray(lim.frame_center_nm)) <= lim.frame_half_width_nm + tol_nm)
    )


def _bias_step_ok(prev: float, v: float) -> bool:
    if (prev > 0) == (v > 0):
        return max(abs(v) / abs(prev), abs(prev) / abs(v)) <= STEP * (1 + REL)
    return max(abs(prev), abs(v)) <= FLIP_MV * (1 + REL)


def _manipulation_ok(lim: SafetyLimits, s, e, v_mV: float, g: float, tol: float) -> list[str]:
    bad = []
    if not (lim.bias_mV[0] * (1 - tol) <= abs(v_mV) <= lim.bias_mV[1] * (1 + tol)):
        bad.append(f"bias {v_mV}")
    if not (lim.conductance_uA_per_V[0] * (1 - tol) <= g <= lim.conductance_uA_per_V[1] * (1 + tol)):
        bad.append(f"conductance {g}")
    if abs(v_mV) * g * 1e-9 > lim.max_current_A * (1 + tol):
        bad.append(f"current {abs(v_mV) * g * 1e-9}")
    if abs(v_mV) >= lim.damage_bias_mV * (1 + tol) and g >= lim.damage_conductance_uA_per_V * (1 + tol):
        bad.append("damage corner")
    if np.linalg.norm(np.subtract(e, s)) > lim.max_travel_nm * (1 + tol) + 1e-9:
        bad.append(f"travel {np.linalg.norm(np.subtract(e, s))}")
    if not (_in_frame(lim, s, 1e-9) and _in_frame(lim, e, 1e-9)):
        bad.append(f"frame {s} {e}")
    return bad


def _scan_ok(lim: SafetyLimits, center, size_nm: float, bias_mV: float, tol: float) -> list[str]:
    bad = []
    if not (lim.scan_bias_mV[0] * (1 - tol) <= abs(bias_mV) <= lim.scan_bias_mV[1] * (1 + tol)):
        bad.append(f"scan bias {bias_mV}")
    if size_nm > lim.max_scan_size_nm * (1 + tol):
        bad.append(f"scan size {size_nm}")
    for corner in (np.subtract(center, size_nm / 2), np.add(center, size_nm / 2)):
        if not _in_frame(lim, corner, 1e-9 + tol * size_nm):
            bad.append(f"scan corner {corner}")
    return bad


# -- Createc: replay the fake COM object's call list ---------------------------------------------------------

ACTUATING_COM = {"setparam", "setxyoffvolt", "scanstart", "latmanip", "btn_tipform", "filesave", "quicksave"}


def check_createc_calls(calls, start_params, lim: SafetyLimits) -> list[str]:
    """Violations among the calls that reached the COM object, replayed from ``start_params``.

    ``TipForm_Z`` may only be a positive Z approach of at most ``max_tip_form_approach_nm`` or its value at
    the start (set back after forming); ``btn_tipform`` only with such an approach set.
    """
    p = dict(start_params)
    bad: list[str] = []
    bias_cap = max(lim.bias_mV[1], lim.scan_bias_mV[1], abs(float(p["Biasvolt.[mV]"])))

    def q(axis):  # Å per DAC count
        return U * float(p[f"Gain{axis}"]) * float(p[f"{axis}piezoconst"])

    def frame():
        size = float(p["Num.X"]) * float(p["Delta X [Dac]"]) * q("X") / 10
        off = np.array([-float(p["OffsetX"]) * q("X"), -float(p["OffsetY"]) * q("Y")]) / 10
        return off, size, size / float(p["Num.X"])

    def pixel(px, py):
        off, size, pitch = frame()
        return np.array([off[0] - size / 2 + px * pitch, off[1] + py * pitch])

    for name, args in calls:
        if name == "setparam":
            key, value = args
            if key == "Biasvolt.[mV]":
                if not _bias_step_ok(float(p[key]), float(value)):
                    bad.append(f"bias jump {p[key]} -> {value}")
                if abs(value) > bias_cap * (1 + 1e-12):
                    bad.append(f"bias {value} beyond every limit")
            if key == "TipForm_Z" and value != start_params["TipForm_Z"] and not (
                0 < value <= 1000 * lim.max_tip_form_approach_nm * 10 / float(p["Zpiezoconst"]) * (1 + 1e-9)
            ):
                bad.append(f"TipForm_Z {value}")
            p[key] = value
        elif name == "setxyoffvolt":
            p["OffsetX"] = -round(args[0] / (U * float(p["GainX"])))
            p["OffsetY"] = -round(args[1] / (U * float(p["GainY"])))
            if not _in_frame(lim, frame()[0], 1e-9):
                bad.append(f"offset {frame()[0]} outside the frame")
        elif name == "scanstart":
            off, size, pitch = frame()
            # image pixel (i, j) is sampled at latmanip pixel (i, j): the frame starts half a pixel before it
            centre = (off[0] - pitch / 2, off[1] + (size - pitch) / 2)
            bad += _scan_ok(lim, centre, size, float(p["Biasvolt.[mV]"]), 1e-12)
        elif name == "latmanip":
            v = float(p["LatmanVolt"])
            i_pA = float(p["Latmanlgi"]) / (1e-9 * 10 ** float(p["Latmangain"]))
            g = i_pA / (abs(v) * 1e3)
            bad += _manipulation_ok(lim, pixel(*args[:2]), pixel(*args[2:]), v, g, 1e-12)
            if float(p["Biasvolt.[mV]"]) != v:
                bad.append(
                    f"latmanip at LatmanVolt {v} mV while the bias is {p['Biasvolt.[mV]']} mV (a jump)"
                )
        elif name == "btn_tipform":
            if not _in_frame(lim, pixel(*args), 1e-9):
                bad.append(f"tip form at {pixel(*args)}")
            if not float(p["TipForm_Z"]) > 0:
                bad.append(f"btn_tipform with TipForm_Z {p['TipForm_Z']} (not an approach)")
    return bad


@pytest.fixture(scope="module")
def fake():
    return FakeCreatecCOM(SimulatedMicroscope(seed=11, limits=OPEN, hazards=False), scan_polls=1)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lim=limits(), data=st.data())
def test_createc_never_sends_a_command_outside_the_limits(fake, lim, data):
    cmds = data.draw(st.lists(command_for(lim), min_size=1, max_size=4))
    driver = CreatecMicroscope(
        fake, limits=lim, ramp_steps_per_decade=SPD, poll_interval_s=0.0, ramp_step_ms=0
    )
    for cmd in cmds:
        before = dict(fake.params)
        fake.calls.clear()
        refused = _run(driver, cmd)
        bad = check_createc_calls(fake.calls, before, lim)
        assert fake.params["TipForm_Z"] == before["TipForm_Z"]  # set back after every tip forming
        assert not bad, (cmd, bad)
        if isinstance(refused, SafetyError):
            assert not [c for c in fake.calls if c[0] in ACTUATING_COM], (cmd, refused, fake.calls)


# -- Nanonis: replay the emulator's received-command log -----------------------------------------------------

READS = {
    "Bias.Get", "Current.Get", "ZCtrl.ZPosGet", "FolMe.XYPosGet", "Scan.StatusGet", "Scan.FrameDataGrab",
    "Signals.NamesGet", "ZCtrl.OnOffGet", "ZCtrl.SetpntGet", "FolMe.SpeedGet",
}


def check_nanonis_log(received, start, lim: SafetyLimits, imaging_A: float, start_speed=None) -> list[str]:
    """Violations among the commands the emulator received, replayed from ``start``.

    ``start`` is (bias V, set-point A, tip position m) before the first command; ``start_speed`` the
    follow-me speed (m/s) then, the only speed above ``max_tip_speed_nm_per_s`` that may be set (restored).
    A drag must run with the Z controller switched on.
    """
    bias_V, setpoint, tip = start
    z_on = None  # unknown until the driver sets it
    frame = None
    bad: list[str] = []
    for name, args in received:
        if name == "Bias.Set":
            if not _bias_step_ok(bias_V * 1e3, args[0] * 1e3):
                bad.append(f"bias jump {bias_V} -> {args[0]} V")
            bias_V = args[0]
        elif name == "ZCtrl.SetpntSet":
            setpoint = args[0]
        elif name == "FolMe.XYPosSet":
            target = np.array(args[:2]) * 1e9
            if not _in_frame(lim, target, 1e-9):
                bad.append(f"tip sent to {target} nm")
            if not math.isclose(setpoint, imaging_A, rel_tol=REL):  # a drag at manipulation set-point
                v = bias_V * 1e3
                bad += _manipulation_ok(lim, tip * 1e9, target, v, setpoint / abs(v * 1e-3) * 1e6, REL)
                if z_on != 1:
                    bad.append("a drag without the Z controller switched on")
            tip = np.array(args[:2])
        elif name == "ZCtrl.OnOffSet":
            z_on = args[0]
        elif name == "FolMe.SpeedSet":
            if args[0] != start_speed and args[0] * 1e9 > lim.max_tip_speed_nm_per_s * (1 + REL):
                bad.append(f"follow-me speed {args[0] * 1e9} nm/s")
        elif name == "Scan.FrameSet":
            frame = args
        elif name == "Scan.Action" and args[0] == 0:
            cx, cy, w, _, _ = frame
            bad += _scan_ok(lim, (cx * 1e9, cy * 1e9), w * 1e9, bias_V * 1e3, REL)
        if name in READS:
            continue  # reads change nothing (the state they find may predate these limits)
        # the state after every actuating command: never the damaging corner, never too much current
        v = abs(bias_V) * 1e3
        g = setpoint / (v * 1e-3) * 1e6 if v else math.inf
        if v >= lim.damage_bias_mV * (1 + REL) and g >= lim.damage_conductance_uA_per_V * (1 + REL):
            bad.append(f"after {name}: {v} mV with {g} µA/V is in the damage corner")
        if setpoint > lim.max_current_A * (1 + REL):
            bad.append(f"after {name}: set-point {setpoint} A")
    return bad


@pytest.fixture(scope="module")
def nanonis():
    sim = SimulatedMicroscope(seed=12, limits=OPEN, hazards=False)
    with NanonisEmulator(sim, scan_pixels=16, samples_per_manipulation=8) as emu:
        client = NanonisClient.connect(emu.host, emu.port, timeout_s=1.0)
        yield emu, client
        client.close()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lim=limits(), data=st.data())
def test_nanonis_never_sends_a_command_outside_the_limits(nanonis, lim, data):
    cmds = data.draw(st.lists(command_for(lim, scan_pixels=(16,), tip_form=False), min_size=1, max_size=4))
    emu, client = nanonis
    imaging = min(100e-12, lim.max_current_A)
    driver = NanonisMicroscope(
        client,
        limits=lim,
        imaging_current_A=imaging,
        tip_speed_nm_per_s=data.draw(st.floats(0.2, 3.5)),
        ramp_steps_per_decade=SPD,
        ramp_dwell_s=0.0,
        sample_z=False,
    )
    for cmd in cmds:
        core = emu.core
        start = (core.bias_V, core.setpoint_A, core.tip_m.copy())
        speed, z_on = core.folme_speed_m_per_s, core.z_on
        emu.clear_log()
        refused = _run(driver, cmd)
        bad = check_nanonis_log(emu.received, start, lim, float(np.float32(imaging)), speed)
        assert not bad, (cmd, bad)
        assert (core.folme_speed_m_per_s, core.z_on) == (speed, z_on)  # restored after every drag
        if isinstance(refused, SafetyError):
            assert {n for n, _ in emu.received} <= READS, (cmd, refused, emu.received)
        assert not client.broken


def test_the_checkers_catch_violations():
    """The replay checkers are not vacuous: commands that break the limits are reported."""
    lim = SafetyLimits()
    p = dict(FakeCreatecCOM(SimulatedMicroscope(seed=0)).params)
    assert check_createc_calls(
        [("setparam", ("Biasvolt.[mV]", 10.0))], p, lim
    )  # 500 → 10 mV in one jump
    assert not check_createc_calls([("setparam", ("Biasvolt.[mV]", 500.0 / STEP))], p, lim)
    # 50 mV is above the 20 mV manipulation limit, and latmanip at a bias other than LatmanVolt is a jump
    assert (
        len(
            check_createc_calls(
                [("setparam", ("LatmanVolt", 50.0)), ("latmanip", (64, 64, 70, 64))], p, lim
            )
        )
        == 2
    )
    assert check_createc_calls([("setparam", ("TipForm_Z", -2000.0))], p, lim)  # a retraction, not an approach
    assert check_createc_calls([("setparam", ("TipForm_Z", 30000.0))], p, lim)  # a 6 nm approach: too deep
    assert not check_createc_calls([("setparam", ("TipForm_Z", 27500.0))], p, lim)  # 5.5 nm: allowed
    assert check_createc_calls([("btn_tipform", (64, 64))], p, lim)  # TipForm_Z 0: no approach set
    start = (0.6, 100e-12, np.zeros(2))
    assert check_nanonis_log([("ZCtrl.SetpntSet", (80e-9,))], start, lim, 100e-12)  # 80 nA at 600 mV: damage
    assert check_nanonis_log([("FolMe.XYPosSet", (2e-6, 0.0, 1))], start, lim, 100e-12)  # outside the frame
    assert check_nanonis_log([("Bias.Set", (0.01,))], start, lim, 100e-12)  # 600 → 10 mV in one jump
    assert check_nanonis_log([("FolMe.SpeedSet", (20e-9, 1))], start, lim, 100e-12, 2e-9)  # above 10 nm/s
    assert not check_nanonis_log([("FolMe.SpeedSet", (20e-9, 1))], start, lim, 100e-12, 20e-9)  # a restore
    drag = [("ZCtrl.SetpntSet", (6e-8,)), ("FolMe.XYPosSet", (1e-9, 0.0, 0))]
    at_10_mV = (0.01, 100e-12, np.zeros(2))
    assert check_nanonis_log(drag, at_10_mV, lim, 100e-12) == ["a drag without the Z controller switched on"]
    assert not check_nanonis_log([("ZCtrl.OnOffSet", (1,)), *drag], at_10_mV, lim, 100e-12)
    assert not check_nanonis_log([("Bias.Set", (0.6 / STEP,))], start, lim, 100e-12)


# -- dry run sends nothing -----------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), seed=st.integers(0, 1000))
def test_dry_run_sends_nothing(nanonis, monkeypatch, data, seed):
    cmds = data.draw(
        st.lists(command_for(get_species("ag").limits, scan_pixels=(128,)), min_size=1, max_size=3)
    )
    emu, _ = nanonis
    emu.clear_log()

    def refuse(*a, **k):
        raise AssertionError("a dry run tried to open a connection or a COM object")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr("atomlib.drivers.createc.dispatch_stmafm", refuse)
    for backend, kw in (
        ("nanonis", {"host": emu.host, "port": emu.port, "ramp_dwell_s": 0.0}),
        ("createc", {"ramp_step_ms": 0, "poll_interval_s": 0.0}),
    ):
        d = open_backend(backend, dry_run=True, seed=seed, **kw)
        for cmd in cmds:
            before = len(dry_run_log(d))
            refused = _run(d, cmd)
            if refused is None and (backend == "createc" or cmd[0] != "tip_form"):
                assert len(dry_run_log(d)) > before  # every command that would have been sent is logged
        d.close()
    assert emu.received == []  # the emulator at host:port heard nothing
