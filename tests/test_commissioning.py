"""Commissioning: the checks pass on the emulators as the instrument behaves, each mis-configured convention is
caught, the record arms only what it describes, and bad input is refused before anything moves."""

from __future__ import annotations

import datetime as dt
import json
import socket

import pytest

from atomlib.backends import arm, command_mode, dry_run_log, open_backend
from atomlib.commissioning import CHECKS, Commissioning
from atomlib.drivers.commissioning_record import CommissioningError, read_record
from atomlib.instrument import SafetyError
from atomlib.sim.twins.nanonis_core import default_signal_names
from atomlib.sim.twins.nanonis_server import NanonisEmulator

EMULATORS = ("createc-emulator", "nanonis-emulator")
NOT_APPLICABLE = {"createc-emulator": {"setpoint_sign"}, "nanonis-emulator": {"tip_form_sign"}}
# The motion and set commands: none may be sent before a refusal.
MOVES = {"setparam", "setxyoffvolt", "scanstart", "latmanip", "btn_tipform", "Bias.Set", "ZCtrl.SetpntSet",
         "ZCtrl.OnOffSet", "FolMe.SpeedSet", "FolMe.XYPosSet", "Scan.FrameSet", "Scan.Action"}


def _commission(backend: str, path, **kw) -> tuple[object, Commissioning, dict]:
    scope = open_backend(backend, seed=0, **kw)
    c = Commissioning(scope, backend)
    c.run_all()
    c.write_record(path)
    return scope, c, json.loads(path.read_text())


@pytest.mark.parametrize("backend", EMULATORS)
def test_every_check_passes_on_an_emulator_that_behaves_like_the_instrument(backend, tmp_path):
    scope, c, rec = _commission(backend, tmp_path / "rec.json")
    try:
        status = {r["name"]: r["status"] for r in rec["checks"]}
        assert list(status) == list(CHECKS)
        assert {n for n, s in status.items() if s == "SKIP"} == NOT_APPLICABLE[backend]
        assert {s for n, s in status.items() if n not in NOT_APPLICABLE[backend]} == {"PASS"}
        assert rec["passed"] is True and rec["dry_run"] is False and rec["backend"] == backend
        assert str(c.results["z_channel"]).startswith("PASS z_channel: image from")
        assert arm(scope, tmp_path / "rec.json") is scope and scope.commissioning["passed"] is True
    finally:
        scope.close()


WRONG = [
    ("createc-emulator", {"convention": {"rows": "last-line-first"}}, "row_order", "rows the other way up"),
    ("createc-emulator", {"convention": {"backward": "mirrored"}}, "backward_scan", "mirrored"),
    ("createc-emulator", {"convention": {"pixel_origin": "top-left"}}, "pixel_origin", "not where the image"),
    ("createc-emulator", {"convention": {"tip_form_sign": -1}}, "tip_form_sign", "sign is inverted"),
    ("nanonis-emulator", {"convention": {"rows": "bottom-first"}}, "row_order", "rows the other way up"),
    ("nanonis-emulator", {"convention": {"backward": "mirrored"}}, "backward_scan", "mirrored"),
    ("nanonis-emulator", {"signed_setpoint": True}, "setpoint_sign", "signed set-point"),
    ("nanonis-emulator", {"signal_names": default_signal_names(30)[:30] + ["Z"] + default_signal_names(30)[31:],
                          "recorded": {30: "Z"}}, "z_channel", "0 signals named 'Z (m)'"),
    ("nanonis-emulator", {"recorded": {14: "Z (m)", 30: "Current (A)"}}, "z_channel", "returned an image named"),
]


@pytest.mark.parametrize(("backend", "wrong", "check", "says"), WRONG, ids=[f"{b}-{c}" for b, _, c, _ in WRONG])
def test_a_wrong_convention_fails_its_check_and_the_record_arms_nothing(backend, wrong, check, says, tmp_path):
    scope, c, rec = _commission(backend, tmp_path / "rec.json", **wrong)
    try:
        result = c.results[check]
        assert result.status == "FAIL" and says in result.saw, result
        assert str(result).startswith(f"FAIL {check}: ")
        assert rec["passed"] is False
        with pytest.raises(CommissioningError, match=f"the commissioning failed: {check}"):
            arm(scope, tmp_path / "rec.json")
        assert scope.commissioning is None
    finally:
        scope.close()


def test_a_failed_commissioning_replaces_an_older_passing_record(tmp_path):
    path = tmp_path / "rec.json"
    _commission("createc-emulator", path)[0].close()
    assert read_record(path)["passed"] is True
    _commission("createc-emulator", path, convention={"rows": "last-line-first"})[0].close()
    assert read_record(path)["passed"] is False


# -- the record: read strictly, refused when stale or in disagreement --------------------------------------


@pytest.fixture(scope="module")
def createc_record(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "createc.json"
    _commission("createc-emulator", path)[0].close()
    return json.loads(path.read_text())


def _write(tmp_path, rec, **changes):
    rec = {**rec, **changes}
    path = tmp_path / "rec.json"
    path.write_text(json.dumps(rec))
    return path


def _arm_createc(path, **kw):
    scope = open_backend("createc-emulator", seed=0, **kw)
    try:
        return arm(scope, path)
    finally:
        scope.close()


def test_a_missing_record_is_refused_with_what_to_do(tmp_path):
    with pytest.raises(CommissioningError, match=r"no commissioning record at .*nothing\.json: run notebooks/"):
        _arm_createc(tmp_path / "nothing.json")


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"passed": "yes"}, r"rec\.json: field 'passed' must be a JSON bool, got 'yes'"),
        ({"schema": "atomlib-commissioning/0"}, r"field 'schema' is 'atomlib-commissioning/0'"),
        ({"created_utc": "yesterday"}, r"field 'created_utc' must be an ISO 8601 time"),
        ({"checks": [{"name": "z_channel", "status": "OK", "saw": ""}]}, r"checks\[0\]'\.status is 'OK'"),
        ({"checks": [{"name": "row_order", "status": "FAIL", "saw": "x"}]}, r"'passed' is True but the failed"),
    ],
)
def test_a_malformed_record_names_the_file_and_the_field(tmp_path, createc_record, changes, match):
    with pytest.raises(CommissioningError, match=match):
        _arm_createc(_write(tmp_path, createc_record, **changes))


def test_a_record_missing_a_field_or_not_json_is_refused(tmp_path, createc_record):
    rec = dict(createc_record)
    del rec["settings"]
    with pytest.raises(CommissioningError, match=r"field\(s\) \['settings'\] missing"):
        _arm_createc(_write(tmp_path, rec))
    (tmp_path / "rec.json").write_text("{not json")
    with pytest.raises(CommissioningError, match="not valid UTF-8 JSON"):
        _arm_createc(tmp_path / "rec.json")


def test_a_record_older_than_its_limit_is_stale(tmp_path, createc_record):
    old = (dt.datetime.now(dt.UTC) - dt.timedelta(days=31)).isoformat()
    path = _write(tmp_path, createc_record, created_utc=old)
    with pytest.raises(CommissioningError, match=r"stale: made 31\.0 days ago .* max_age_days=30"):
        _arm_createc(path)
    scope = open_backend("createc-emulator", seed=0)
    assert arm(scope, path, max_age_days=40) is scope  # the limit is a parameter
    future = (dt.datetime.now(dt.UTC) + dt.timedelta(days=2)).isoformat()
    with pytest.raises(CommissioningError, match="lies in the future"):
        _arm_createc(_write(tmp_path, createc_record, created_utc=future))


def test_changed_instrument_settings_make_the_record_stale(tmp_path, createc_record):
    path = _write(tmp_path, createc_record)
    with pytest.raises(CommissioningError, match=r"settings changed .*GainX: 5\.0 now, 10\.0 in the record"):
        _arm_createc(path, params={"GainX": 5.0})


def test_a_record_disagreeing_with_the_driver_configuration_is_refused(tmp_path):
    path = tmp_path / "rec.json"
    _commission("nanonis-emulator", path)[0].close()
    with pytest.raises(CommissioningError, match=r"conventions differ .*rows_top_first: False now, True in the"):
        scope = open_backend("nanonis-emulator", seed=0, rows_top_first=False, record=path)
    # and a record for one backend never arms another
    with pytest.raises(CommissioningError, match=r"made for backend 'nanonis-emulator' .*not for 'createc-emulator'"):
        _arm_createc(path)
    scope = open_backend("nanonis-emulator", seed=0, z_channel_index=14)  # Z moved to another slot
    with pytest.raises(CommissioningError, match=r"settings changed .*signal_names"):
        arm(scope, path)
    scope.close()


def test_a_dry_run_record_arms_nothing(tmp_path):
    scope = open_backend("createc", dry_run=True, seed=0)
    c = Commissioning(scope, "createc")
    c.run_all()
    assert "dry-run rehearsal" in c.write_record(tmp_path / "rec.json")
    assert read_record(tmp_path / "rec.json")["dry_run"] is True
    assert c.driver_verdict(tmp_path / "rec.json").startswith("REFUSED by the driver")
    assert "made in a dry run" in c.driver_verdict(tmp_path / "rec.json")
    scope.close()


# -- arming ----------------------------------------------------------------------------------------------------


def test_a_live_hardware_backend_needs_a_record_and_asks_for_none_of_the_instrument_before(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("opened a connection or a COM object without a record")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr("atomlib.drivers.createc.dispatch_stmafm", refuse)
    with pytest.raises(CommissioningError, match="refusing to arm a Createc instrument without a commissioning"):
        open_backend("createc")
    with pytest.raises(CommissioningError, match="refusing to arm a Nanonis instrument without a commissioning"):
        open_backend("nanonis", host="192.0.2.1")
    with pytest.raises(ValueError, match="a dry run of 'createc' sends nothing and takes no commissioning record"):
        open_backend("createc", dry_run=True, record="rec.json")


def test_arm_turns_a_dry_run_into_live_commands_only_with_a_verified_record(tmp_path):
    """A Nanonis emulator on loopback stands in for the instrument at host:port."""
    path = tmp_path / "rec.json"
    with NanonisEmulator(seed=0) as emu:
        where = {"host": emu.host, "port": emu.port, "ramp_dwell_s": 0.0}
        scope = open_backend("nanonis", commissioning=True, **where)
        c = Commissioning(scope, "nanonis")
        c.run_all()
        assert c.write_record(path).startswith("PASSED")
        scope.close()
        dry = open_backend("nanonis", dry_run=True, **where)
        with pytest.raises(CommissioningError, match="no commissioning record"):
            arm(dry, tmp_path / "other.json")
        assert command_mode(dry) == "DRY-RUN" and len(dry_run_log(dry)) == 0  # still a dry run, still open
        emu.clear_log()
        live = arm(dry, path)
        try:
            assert command_mode(live) == "ARMED" and live.commissioning["backend"] == "nanonis"
            assert [name for name, _ in emu.received] == ["Signals.NamesGet"]  # verified read-only first
            live.bias_mV()
            assert emu.received[-1][0] == "Bias.Get"
        finally:
            live.close()
        emu.core.signal_names[5] = "Input 6 renamed (V)"  # the instrument's setup changed since commissioning
        dry = open_backend("nanonis", dry_run=True, **where)
        with pytest.raises(CommissioningError, match="settings changed"):
            arm(dry, path)
        dry.close()


def test_arm_refuses_the_simulator_and_foreign_objects():
    with pytest.raises(ValueError, match="arm\\(\\) takes a driver opened with open_backend"):
        arm(open_backend("sim", seed=0), "rec.json")


# -- bad input gets a clear error before anything moves --------------------------------------------------------


def test_a_record_that_disagrees_with_the_instrument_is_refused_before_anything_moves(tmp_path, createc_record):
    scope = open_backend("createc-emulator", seed=0, params={"Xpiezoconst": 21.0})
    try:
        scope.com.calls.clear()
        with pytest.raises(CommissioningError, match=r"Xpiezoconst: 21\.0 now, 20\.0 in the record"):
            arm(scope, _write(tmp_path, createc_record))
        assert {name for name, _ in scope.com.calls} <= {"getparam"}
    finally:
        scope.close()


def test_a_signal_list_without_z_fails_commissioning_before_anything_moves():
    names = [n if n != "Z (m)" else "Z height" for n in default_signal_names(30)]
    with NanonisEmulator(seed=0, signal_names=names, recorded={30: "Z height"}) as emu:
        scope = open_backend("nanonis", commissioning=True, host=emu.host, port=emu.port)
        try:
            r = Commissioning(scope, "nanonis").check_z_channel()
            assert r.status == "FAIL" and "0 signals named 'Z (m)'" in r.saw and "'Z height'" in r.saw
            assert not {name for name, _ in emu.received} & MOVES
        finally:
            scope.close()


def test_pixels_outside_the_frame_are_refused_before_anything_moves():
    scope = open_backend("createc-emulator", seed=0)
    try:
        scope.com.calls.clear()
        with pytest.raises(SafetyError, match=r"outside the allowed frame"):
            scope.lateral_manipulation((0.0, 0.0), (1500.0, 0.0), 10.0, 6.0)
        with pytest.raises(SafetyError, match=r"tip-forming point=\[1500\.0, 0\.0\] nm is outside the allowed"):
            scope.tip_form((1500.0, 0.0), 0.2)
        assert not {name for name, _ in scope.com.calls} & MOVES
    finally:
        scope.close()


def test_a_drag_speed_above_the_ceiling_is_refused_before_anything_moves():
    with NanonisEmulator(seed=0) as emu:
        scope = open_backend("nanonis", commissioning=True, host=emu.host, port=emu.port, tip_speed_nm_per_s=25.0)
        try:
            with pytest.raises(SafetyError, match=r"tip speed 25\.0 nm/s .* max_tip_speed_nm_per_s=10\.0 nm/s"):
                scope.lateral_manipulation((0.0, 0.0), (0.5, 0.0), 10.0, 6.0)
            assert not {name for name, _ in emu.received} & MOVES
        finally:
            scope.close()


def test_commissioning_refuses_the_simulator_and_a_drag_beyond_the_travel_limit():
    with pytest.raises(TypeError, match="the simulator has no conventions to check"):
        Commissioning(open_backend("sim", seed=0), "sim")
    scope = open_backend("createc-emulator", seed=0)
    with pytest.raises(ValueError, match=r"drag_nm=9\.0 must be in \(0, max_travel_nm=4\.0\] nm"):
        Commissioning(scope, "createc-emulator", drag_nm=9.0)


@pytest.mark.parametrize(
    ("backend", "shows"),
    [("createc-emulator", ["Xpiezoconst = 20.0", "GainX = 10.0", "Zpiezoconst = 2.0", "frame: 128 × 128 px"]),
     ("nanonis-emulator", ["128 signals: 0: Current (A), 24: Bias (V), 30: Z (m)", "frame_size_nm = (7.0",
                           "z_controller_on = True"])],
)
def test_the_instrument_settings_are_read_and_shown(backend, shows):
    scope = open_backend(backend, seed=0)
    try:
        text = Commissioning(scope, backend).describe_instrument()
        for s in shows:
            assert s in text, text
    finally:
        scope.close()


def test_rows_bottom_first_pass_once_the_driver_is_told_and_the_record_holds_that(tmp_path):
    path = tmp_path / "rec.json"
    scope, _, rec = _commission("nanonis-emulator", path, convention={"rows": "bottom-first"}, rows_top_first=False)
    try:
        assert rec["passed"] is True and rec["conventions"]["rows_top_first"] is False
        assert arm(scope, path) is scope
    finally:
        scope.close()


def test_z_listed_under_another_slot_is_found_by_name_and_the_record_holds_the_list(tmp_path):
    scope, c, rec = _commission("nanonis-emulator", tmp_path / "rec.json", z_channel_index=14)
    try:
        assert c.results["z_channel"].saw.startswith("image from (14, 'Z (m)')")
        assert rec["passed"] is True and rec["settings"]["signal_names"][14] == "Z (m)"
    finally:
        scope.close()


def test_a_missing_record_is_refused_before_the_instrument_is_touched(tmp_path):
    from atomlib.drivers.createc import CreatecMicroscope
    from atomlib.drivers.nanonis import NanonisMicroscope

    missing = tmp_path / "none.json"
    # Nothing listens on port 1 and there is no STMAFM here: the record is read before either is tried.
    with pytest.raises(CommissioningError, match="no commissioning record at"):
        NanonisMicroscope.connect("127.0.0.1", 1, record=missing)
    with pytest.raises(CommissioningError, match="no commissioning record at"):
        CreatecMicroscope.connect(record=missing)
