"""The Nanonis TCP client and driver: framing byte for byte (the vendor's worked example), typed coding,
injected faults on the loopback emulator (each a clear error, never a hang or a wrong value), and the driver's
command sequences, record units and restore-on-error behaviour."""

from __future__ import annotations

import math
import socket
import time
from dataclasses import replace

import numpy as np
import pytest

from atomlib.backends import dry_run_log, open_backend
from atomlib.drivers.nanonis import (
    NanonisChannelError,
    NanonisClient,
    NanonisConventionError,
    NanonisMicroscope,
    SocketTransport,
)
from atomlib.drivers.nanonis_wire import (
    COMMANDS,
    NanonisError,
    NanonisProtocolError,
    NanonisTimeout,
    encode_reply,
    encode_request,
    pack_values,
)
from atomlib.instrument import SafetyError, SafetyLimits, ScanRegion, bias_ramp_mV
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.twins.nanonis_server import NanonisEmulator

TIMEOUT_S = 0.5  # short timeouts keep the fault tests fast


def name32(name: str) -> bytes:
    return name.encode("ascii").ljust(32, b"\x00")


def h(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


# The vendor document's worked example: FolMe.XYPosGet with body 00000001 answers x = 5 nm, y = −5 nm.
XYPOSGET_REQUEST = name32("FolMe.XYPosGet") + h("00000004 0001 0000") + h("00000001")
XYPOSGET_REPLY = (
    name32("FolMe.XYPosGet")
    + h("00000018 00000000")
    + h("3E35798EE2308C3A BE35798EE2308C3A 00000000 00000000")
)


@pytest.fixture
def pair():
    a, b = socket.socketpair()
    client = NanonisClient(SocketTransport(a), timeout_s=TIMEOUT_S)
    yield client, b
    client.close()
    b.close()


def _drain(sock: socket.socket) -> bytes:
    sock.setblocking(False)
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except BlockingIOError:
        pass
    sock.setblocking(True)
    return out


# -- framing, byte for byte ----------------------------------------------------------------------------------


def test_request_framing_matches_the_vendor_document():
    assert encode_request("FolMe.XYPosGet", pack_values(("u32",), (1,))) == XYPOSGET_REQUEST
    assert len(XYPOSGET_REQUEST) == 40 + 4


def test_vendor_worked_example_decodes_to_plus_minus_5_nm(pair):
    client, server = pair
    server.sendall(XYPOSGET_REPLY)
    x, y = client.call("FolMe.XYPosGet", 1)
    assert (x, y) == (5e-9, -5e-9)
    assert _drain(server) == XYPOSGET_REQUEST


def test_emulator_answers_the_worked_example_byte_for_byte():
    with NanonisEmulator(SimulatedMicroscope(seed=0), keep_raw=True) as emu:
        emu.core.tip_m = np.array([5e-9, -5e-9])
        client = NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S)
        assert client.call("FolMe.XYPosGet", 1) == (5e-9, -5e-9)
        client.close()
        assert emu.raw_requests == [XYPOSGET_REQUEST]
        assert emu.raw_replies == [XYPOSGET_REPLY]
        assert emu.received == [("FolMe.XYPosGet", (1,))]


@pytest.mark.parametrize(
    "command, args, body_hex",
    [
        ("Bias.Set", (0.01,), "3C23D70A"),
        ("Bias.Get", (), ""),
        ("ZCtrl.SetpntSet", (60e-9,), "3380D959"),
        ("ZCtrl.OnOffSet", (1,), "00000001"),
        ("FolMe.XYPosSet", (5e-9, -5e-9, 1), "3E35798EE2308C3A BE35798EE2308C3A 00000001"),
        ("Scan.FrameSet", (1e-9, -2e-9, 7e-9, 7e-9, 0.0), "3089705F B109705F 31F084A7 31F084A7 00000000"),
        ("Scan.Action", (0, 1), "0000 00000001"),
        ("Scan.WaitEndOfScan", (1000,), "000003E8"),
        ("Scan.FrameDataGrab", (30, 1), "0000001E 00000001"),
    ],
)
def test_typed_request_encoding(command, args, body_hex):
    body = h(body_hex)
    assert pack_values(COMMANDS[command].args, args) == body
    assert (
        encode_request(command, body)
        == name32(command) + len(body).to_bytes(4, "big") + h("0001 0000") + body
    )


def test_typed_reply_decoding_of_strings_and_2d_arrays(pair):
    client, server = pair
    server.sendall(encode_reply("Scan.WaitEndOfScan", h("00000000 00000005") + b"a.sxm"))
    assert client.call("Scan.WaitEndOfScan", 1000) == (0, "a.sxm")
    data = np.arange(6, dtype=">f4").reshape(2, 3)
    body = h("00000005") + b"Z (m)" + h("00000002 00000003") + data.tobytes() + h("00000001")
    server.sendall(encode_reply("Scan.FrameDataGrab", body))
    name, img, direction = client.call("Scan.FrameDataGrab", 30, 1)
    assert name == "Z (m)" and direction == 1
    np.testing.assert_array_equal(img, [[0, 1, 2], [3, 4, 5]])  # row-major


@pytest.mark.parametrize(
    "command, args, match",
    [
        ("Bias.Set", (math.nan,), "finite"),
        ("Bias.Set", (), "expected 1 values"),
        ("ZCtrl.OnOffSet", (-1,), "outside"),
        ("Scan.Action", (0.5, 1), "integer"),
        ("Bias.Explode", (), "unknown Nanonis command"),
    ],
)
def test_bad_arguments_are_refused_before_sending(pair, command, args, match):
    client, server = pair
    with pytest.raises(ValueError, match=match):
        client.call(command, *args)
    assert _drain(server) == b""


@pytest.mark.parametrize(
    "reply, match",
    [
        (name32("Bias.Get") + h("FFFFFFFF 00000000"), "declares a body of -1 bytes"),
        (name32("Bias.Get") + h("0000000C 00000000") + h("3F000000 00000000 00000005"), "description"),
        (name32("Bias.Get") + h("00000004 00000000") + h("3F000000"), "error status"),
        (name32("Bias.Get") + h("00000010"), "timed out|closed"),
    ],
)
def test_malformed_replies_are_protocol_errors(pair, reply, match):
    client, server = pair
    server.sendall(reply)
    if reply.endswith(h("00000010")):
        server.shutdown(socket.SHUT_WR)
    with pytest.raises(NanonisProtocolError, match=match):
        client.call("Bias.Get")
    assert client.broken
    with pytest.raises(NanonisProtocolError, match="earlier error"):
        client.call("Bias.Get")


# -- injected faults on the loopback server ------------------------------------------------------------------


@pytest.fixture(scope="module")
def emu():
    sim = SimulatedMicroscope(tip="tip2", seed=3, hazards=False, drift_nm_per_h=0.0)
    with NanonisEmulator(sim, scan_pixels=32) as e:
        yield e


@pytest.fixture
def client(emu):
    emu.clear_faults()
    emu.clear_log()
    c = NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S)
    c.call("Bias.Set", 0.25)
    yield c
    c.close()
    emu.clear_faults()


class _CountingSocket:
    """Wraps a socket and counts recv_into calls (how many packets a reply arrived in)."""

    def __init__(self, sock):
        self._sock, self.recvs = sock, 0

    def recv_into(self, *a):
        self.recvs += 1
        return self._sock.recv_into(*a)

    def __getattr__(self, name):
        return getattr(self._sock, name)


def test_reply_split_into_many_small_packets(emu, client):
    counting = _CountingSocket(client.transport.sock)
    client.transport.sock = counting
    emu.core.tip_m = np.array([5e-9, -5e-9])
    emu.inject("split", command="FolMe.XYPosGet", chunk_bytes=1, pause_s=0.0005)
    assert client.call("FolMe.XYPosGet", 1) == (5e-9, -5e-9)
    assert counting.recvs > 20  # 64 bytes arrived in pieces and were reassembled


def test_image_split_into_packets_arrives_whole(emu, client):
    client.call("Scan.FrameSet", 0.0, 0.0, 5e-9, 5e-9, 0.0)
    client.call("Scan.Action", 0, 1)
    emu.inject("split", command="Scan.FrameDataGrab", chunk_bytes=997, pause_s=0.0002)
    name, img, _ = client.call("Scan.FrameDataGrab", 30, 1)
    assert name == "Z (m)"
    np.testing.assert_allclose(img[::-1] * 1e9, emu.core.images[0], rtol=1e-6, atol=1e-9)


def test_reply_slower_than_the_timeout_raises_and_never_misreads(emu, client):
    emu.inject("delay", command="Bias.Get", delay_s=1.5)
    t0 = time.monotonic()
    with pytest.raises(NanonisTimeout, match="timed out waiting for the reply header of Bias.Get"):
        client.call("Bias.Get")
    assert time.monotonic() - t0 < TIMEOUT_S + 0.4
    # The late reply must not be read as the answer to a later command: the connection is closed.
    with pytest.raises(NanonisProtocolError, match="earlier error"):
        client.call("Current.Get")
    fresh = NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S)
    assert fresh.call("Bias.Get") == (0.25,)
    fresh.close()


def test_error_status_with_description(emu, client):
    emu.inject("error", command="Bias.Set", status=42, description="Bias out of range")
    with pytest.raises(NanonisError, match="Bias.Set failed with error status 42: Bias out of range") as info:
        client.call("Bias.Set", 3.0)
    assert (info.value.status, info.value.description, info.value.command) == (
        42,
        "Bias out of range",
        "Bias.Set",
    )
    assert not client.broken
    assert client.call("Bias.Get") == (0.25,)  # not executed, and the connection is still in step


def test_error_status_from_the_instrument_itself(emu, client):
    client.call("Scan.FrameSet", 0.0, 0.0, 5e-9, 5e-9, 0.0)
    client.call("Scan.Action", 0, 1)
    with pytest.raises(NanonisError, match="channel 7 is not recorded"):
        client.call("Scan.FrameDataGrab", 7, 1)
    assert not client.broken


def test_reply_with_a_wrong_command_name(emu, client):
    emu.inject("wrong_name", command="Bias.Get", name="Current.Get")
    with pytest.raises(NanonisProtocolError, match="sent 'Bias.Get' but the reply is for 'Current.Get'"):
        client.call("Bias.Get")
    assert client.broken


def test_disconnect_in_the_middle_of_a_body(emu, client):
    client.call("Scan.FrameSet", 0.0, 0.0, 5e-9, 5e-9, 0.0)
    client.call("Scan.Action", 0, 1)
    emu.inject("disconnect", command="Scan.FrameDataGrab", fraction=0.5)
    with pytest.raises(
        NanonisProtocolError, match=r"closed by the server after \d+ of \d+ bytes of the \d+-byte reply"
    ):
        client.call("Scan.FrameDataGrab", 30, 1)


def test_connect_to_nothing_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(NanonisProtocolError, match=f"cannot connect to Nanonis at 127.0.0.1:{port}"):
        NanonisClient.connect("127.0.0.1", port, timeout_s=TIMEOUT_S)


# -- the driver ----------------------------------------------------------------------------------------------


def _f32(v: float) -> float:
    return float(np.float32(v))


@pytest.fixture
def scope_emu():
    sim = SimulatedMicroscope(tip="tip2", seed=5, hazards=False, drift_nm_per_h=0.0)
    with NanonisEmulator(sim, keep_raw=False) as e:
        yield e


@pytest.fixture
def scope(scope_emu):
    client = NanonisClient.connect(scope_emu.host, scope_emu.port, timeout_s=TIMEOUT_S)
    d = NanonisMicroscope(client, ramp_steps_per_decade=2, ramp_dwell_s=0.0)
    yield d
    d.close()


def test_manipulation_command_sequence_and_record_units(scope, scope_emu):
    emu = scope_emu
    m = scope.lateral_manipulation((0.0, 0.0), (1.0, 0.2), 10.0, 6.0)
    down = [188.0301546543197, 70.71067811865476, 26.591479484724942, 10.0]
    up = [26.591479484724942, 70.71067811865476, 188.0301546543197, 500.0]
    n = len(m.current_A)
    expected = (
        [("Bias.Get", ()), ("ZCtrl.OnOffGet", ()), ("FolMe.SpeedGet", ())]
        # Z controller on and the drag speed (1 nm/s, custom) set explicitly, then to the start
        + [("ZCtrl.OnOffSet", (1,)), ("FolMe.SpeedSet", (_f32(1e-9), 1)), ("FolMe.XYPosSet", (0.0, 0.0, 1))]
        + [("Bias.Set", (_f32(v * 1e-3),)) for v in down]
        + [("ZCtrl.SetpntSet", (_f32(60e-9),)), ("FolMe.XYPosSet", (1.0 * 1e-9, 0.2 * 1e-9, 0))]
        + [("Current.Get", ()), ("FolMe.XYPosGet", (1,)), ("ZCtrl.ZPosGet", ())] * n
        + [("ZCtrl.SetpntSet", (_f32(100e-12),)), ("Bias.Get", ())]
        # the ramp back starts from the float32 read-back of 10 mV
        + [("Bias.Set", (_f32(v * 1e-3),)) for v in bias_ramp_from(_f32(0.01) * 1e3, 500.0)]
        # and the follow-me speed and the Z controller state as they were
        + [("FolMe.SpeedSet", (_f32(2e-9), 0)), ("ZCtrl.OnOffSet", (1,))]
    )
    assert emu.received == expected
    assert [round(v * 1e3, 3) for (name, (v,)) in expected[-6:-2]] == pytest.approx(up, abs=1e-3)
    truth = emu.core.last_manipulation
    assert n == 64 and truth.bias_mV == pytest.approx(10.0, rel=1e-7)
    assert truth.conductance_uA_per_V == pytest.approx(6.0, rel=1e-6)
    assert np.all((m.current_A > 30e-9) & (m.current_A < 100e-9))  # amperes around 60 nA
    assert (m.tip_x_nm[-1], m.tip_y_nm[-1]) == pytest.approx((1.0, 0.2), abs=1e-9)  # nm
    assert np.all(np.diff(m.time_s) >= 0) and m.time_s[0] >= 0
    idx = np.round(np.linspace(0, len(truth.current_A) - 1, 64)).astype(int)
    np.testing.assert_allclose(m.current_A, truth.current_A[idx].astype(np.float32), rtol=1e-6)
    assert emu.core.setpoint_A == _f32(100e-12) and emu.core.bias_V == _f32(0.5)


def bias_ramp_from(a, b):
    return bias_ramp_mV(a, b, 2)


def test_scan_command_sequence_orientation_and_units(scope, scope_emu):
    emu = scope_emu
    region = ScanRegion((1.0, -0.5), 7.0, 128)
    scan = scope.scan(region, 500.0)
    assert emu.received == [
        ("Signals.NamesGet", ()),
        ("Bias.Get", ()),
        ("ZCtrl.SetpntSet", (_f32(100e-12),)),
        ("Scan.FrameSet", (_f32(1e-9), _f32(-0.5e-9), _f32(7e-9), _f32(7e-9), 0.0)),
        ("Scan.Action", (0, 1)),
        ("Scan.WaitEndOfScan", (900_000,)),
        ("Scan.FrameDataGrab", (30, 1)),
        ("Scan.FrameDataGrab", (30, 0)),
    ]
    fwd, bwd = emu.core.images
    # m on the wire (float32), nm in the Scan, rows flipped back to row 0 = low y
    np.testing.assert_allclose(scan.forward_nm, fwd, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(scan.backward_nm, bwd, rtol=1e-6, atol=1e-9)
    assert scan.region == region and scan.metadata["z_channel"] == (30, "Z (m)")


def test_signals_namesget_byte_layout_and_the_emulator_names_its_channels():
    # Signals.NamesGet returns int32 size of the names block · int32 count · count × (int32 length · bytes).
    body = h("00000018 00000002") + h("0000000B") + b"Current (A)" + h("00000005") + b"Z (m)"
    assert pack_values(COMMANDS["Signals.NamesGet"].returns, (["Current (A)", "Z (m)"],)) == body
    with NanonisEmulator(SimulatedMicroscope(seed=0), keep_raw=True) as emu:
        client = NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S)
        (names,) = client.call("Signals.NamesGet")
        client.close()
        assert emu.raw_requests == [name32("Signals.NamesGet") + h("00000000 0001 0000")]
    assert len(names) == 128 and names[0] == "Current (A)" and names[24] == "Bias (V)" and names[30] == "Z (m)"


def test_z_channel_is_chosen_by_name_from_the_signal_list():
    # An instrument that lists Z in slot 14 (as the public code's instruments do) and the current in 30:
    # the driver grabs slot 14, not a fixed index.
    from atomlib.sim.twins.nanonis_core import default_signal_names

    names = default_signal_names(z_channel_index=14, current_index=30)
    sim = SimulatedMicroscope(tip="tip2", seed=5, hazards=False, drift_nm_per_h=0.0)
    with NanonisEmulator(sim, z_channel_index=14, signal_names=names) as emu:
        d = NanonisMicroscope(NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S), ramp_dwell_s=0.0)
        scan = d.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
        d.close()
        grabs = [a for n, a in emu.received if n == "Scan.FrameDataGrab"]
        assert grabs == [(14, 1), (14, 0)]
        np.testing.assert_allclose(scan.forward_nm, emu.core.images[0], rtol=1e-6, atol=1e-9)


def test_an_image_named_other_than_z_is_refused():
    # The signal list says Z is slot 30, but this instrument's image channel 30 is the current.
    sim = SimulatedMicroscope(tip="tip2", seed=5, hazards=False, drift_nm_per_h=0.0)
    with NanonisEmulator(sim, recorded={30: "Current (A)", 14: "Z (m)"}) as emu:
        d = NanonisMicroscope(NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S), ramp_dwell_s=0.0)
        with pytest.raises(NanonisChannelError, match="returned an image named 'Current \\(A\\)'"):
            d.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
        d.close()


def test_a_signal_list_without_z_is_refused_before_anything_moves():
    names = [f"Input {k} (V)" for k in range(128)]
    with NanonisEmulator(SimulatedMicroscope(seed=0), signal_names=names) as emu:
        d = NanonisMicroscope(NanonisClient.connect(emu.host, emu.port, timeout_s=TIMEOUT_S), ramp_dwell_s=0.0)
        with pytest.raises(NanonisChannelError, match="0 signals named 'Z \\(m\\)'.*set z_channel_name"):
            d.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
        d.close()
        assert emu.received == [("Signals.NamesGet", ())]


def test_scan_with_a_different_pixel_count_is_refused(scope):
    with pytest.raises(ValueError, match="set the scan module's pixels"):
        scope.scan(ScanRegion((0.0, 0.0), 7.0, 64), 500.0)


def test_imaging_in_the_damage_corner_is_refused_before_sending(scope, scope_emu):
    emu = scope_emu
    scope.limits = SafetyLimits(damage_bias_mV=400.0, damage_conductance_uA_per_V=1e-4)
    emu.clear_log()
    with pytest.raises(SafetyError, match="damaging corner"):
        scope.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
    assert emu.received == []


def test_error_mid_manipulation_restores_setpoint_then_bias(scope, scope_emu):
    emu = scope_emu
    emu.inject("error", command="Current.Get", status=9, description="current amplifier overload")
    with pytest.raises(NanonisError, match="overload"):
        scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)
    names = [n for n, _ in emu.received]
    i = names.index("Current.Get")
    assert names[i + 1] == "ZCtrl.SetpntSet" and emu.received[i + 1][1] == (_f32(100e-12),)
    assert names[i + 2 :] == ["Bias.Get"] + ["Bias.Set"] * 4 + ["FolMe.SpeedSet", "ZCtrl.OnOffSet"]
    assert emu.core.setpoint_A == _f32(100e-12) and emu.core.bias_V == _f32(0.5)


def test_z_controller_and_speed_are_set_for_the_drag_and_restored_also_on_error(scope, scope_emu):
    emu = scope_emu
    emu.core.z_on, emu.core.folme_speed_m_per_s, emu.core.folme_custom_speed = False, _f32(5e-9), 0
    scope.options = replace(scope.options, tip_speed_nm_per_s=2.5)
    scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)
    names = [n for n, _ in emu.received]
    assert emu.received[names.index("ZCtrl.OnOffSet")] == ("ZCtrl.OnOffSet", (1,))
    assert emu.received[names.index("FolMe.SpeedSet")] == ("FolMe.SpeedSet", (_f32(2.5e-9), 1))
    assert names.index("ZCtrl.OnOffSet") < names.index("FolMe.XYPosSet")  # feedback on before the tip moves
    assert (emu.core.z_on, emu.core.folme_speed_m_per_s, emu.core.folme_custom_speed) == (False, _f32(5e-9), 0)
    emu.inject("error", command="FolMe.XYPosGet", status=9, description="follow-me fault")
    with pytest.raises(NanonisError, match="follow-me fault"):
        scope.lateral_manipulation((1.0, 0.0), (2.0, 0.0), 10.0, 6.0)
    assert (emu.core.z_on, emu.core.folme_speed_m_per_s, emu.core.folme_custom_speed) == (False, _f32(5e-9), 0)
    assert emu.core.setpoint_A == _f32(100e-12) and emu.core.bias_V == _f32(0.5)


def test_a_tip_speed_above_the_ceiling_is_refused_before_anything_moves(scope, scope_emu):
    scope.options = replace(scope.options, tip_speed_nm_per_s=12.0)
    with pytest.raises(SafetyError, match="tip speed 12.0 nm/s .* exceeds max_tip_speed_nm_per_s=10.0 nm/s"):
        scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)
    assert scope_emu.received == []
    scope.limits = SafetyLimits(max_tip_speed_nm_per_s=20.0)
    scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)  # allowed under a higher ceiling


def test_set_point_at_negative_bias_is_checked_not_assumed(scope, scope_emu):
    emu = scope_emu
    m = scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), -10.0, 6.0)
    # the controller regulates the set-point's magnitude: the measured current carries the bias' sign
    assert m.metadata["imaging_current_at_bias_A"] == pytest.approx(-100e-12, rel=1e-6)
    emu.core.signed_setpoint = True  # an instrument that regulates on a signed set-point
    emu.clear_log()
    with pytest.raises(NanonisConventionError, match="does not regulate a positive set-point at negative bias"):
        scope.lateral_manipulation((1.0, 0.0), (0.0, 0.0), -10.0, 6.0)
    setpoints = [a[0] for n, a in emu.received if n == "ZCtrl.SetpntSet"]
    assert setpoints == [_f32(100e-12)]  # the manipulation set-point was never sent; imaging restored
    assert emu.core.setpoint_A == _f32(100e-12) and emu.core.bias_V == _f32(0.5)
    assert emu.core.last_manipulation.bias_mV == pytest.approx(-10.0, rel=1e-6)  # only the first drag ran


def test_disconnect_mid_manipulation_reconnects_and_restores(scope, scope_emu):
    emu = scope_emu
    emu.inject("disconnect", command="FolMe.XYPosGet", fraction=0.3)
    with pytest.raises(NanonisProtocolError, match="closed by the server"):
        scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)
    assert not scope.client.broken  # reopened
    assert emu.core.setpoint_A == _f32(100e-12) and emu.core.bias_V == _f32(0.5)
    scope.lateral_manipulation((1.0, 0.0), (1.5, 0.0), 10.0, 6.0)  # and usable again


def test_tip_that_never_arrives_times_out_and_restores(scope, scope_emu, monkeypatch):
    emu = scope_emu
    monkeypatch.setattr(emu.core, "_cmd_FolMe_XYPosGet", lambda wait: (0.0, 0.0))
    monkeypatch.setattr(emu.core, "samples_per_manipulation", 10**6)
    scope.options = replace(scope.options, move_timeout_margin_s=0.2, tip_speed_nm_per_s=100.0)
    scope.limits = SafetyLimits(max_tip_speed_nm_per_s=100.0)
    t0 = time.monotonic()
    with pytest.raises(NanonisTimeout, match="did not reach the end"):
        scope.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)
    assert time.monotonic() - t0 < 2.0
    assert emu.core.setpoint_A == _f32(100e-12) and emu.core.bias_V == _f32(0.5)


def test_scan_that_times_out_is_stopped(scope, scope_emu, monkeypatch):
    emu = scope_emu
    monkeypatch.setattr(emu.core, "_cmd_Scan_WaitEndOfScan", lambda ms: (1, ""))
    with pytest.raises(NanonisTimeout, match="did not finish"):
        scope.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
    assert emu.received[-1] == ("Scan.Action", (1, 1))


def test_dry_run_opens_no_socket(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("dry run tried to open a connection")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    d = open_backend("nanonis", host="192.0.2.1", dry_run=True, seed=0, ramp_dwell_s=0.0)
    d.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
    d.lateral_manipulation((0.0, 0.0), (1.0, 0.0), 10.0, 6.0)
    names = dry_run_log(d).names()
    assert names[:4] == ["Signals.NamesGet", "Bias.Get", "ZCtrl.SetpntSet", "Scan.FrameSet"]
    assert "FolMe.XYPosSet" in names and names.count("Current.Get") == 64
    d.close()


def test_driver_rejects_bad_configuration():
    with pytest.raises(SafetyError, match="imaging_current_A"):
        NanonisMicroscope(NanonisClient(None), imaging_current_A=1e-6)
    with pytest.raises(ValueError, match="z_channel_name"):
        NanonisMicroscope(NanonisClient(None), z_channel_name="")
    with pytest.raises(ValueError, match="host"):
        NanonisMicroscope.connect()
