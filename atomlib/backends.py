"""The composition root: every Microscope backend by name (for the CLI, notebooks, scripts).

This is the one module that knows both the vendor drivers (:mod:`atomlib.drivers`) and the simulator with its
twins (:mod:`atomlib.sim`, :mod:`atomlib.sim.twins`); the drivers never learn whether they talk to an
instrument, a twin or a dry run, because each backend here hands its driver the transport.

=================== ==========================================================================================
name                what it opens
=================== ==========================================================================================
``sim``             :class:`~atomlib.sim.microscope.SimulatedMicroscope`
``createc``         :class:`~atomlib.drivers.createc.CreatecMicroscope` on the STMAFM COM object (Windows)
``nanonis``         :class:`~atomlib.drivers.nanonis.NanonisMicroscope` over TCP to ``host``:``port``
``createc-emulator`` the Createc driver on a :class:`~atomlib.sim.twins.createc_com.FakeCreatecCOM`
``nanonis-emulator`` the Nanonis driver over loopback TCP to a
                    :class:`~atomlib.sim.twins.nanonis_server.NanonisEmulator` it starts (and stops on
                    ``close()``)
=================== ==========================================================================================

``dry_run=True`` (the hardware backends of :data:`DRY_RUNS`: ``createc``, ``nanonis``) gives the same driver
on a dry-run transport of :mod:`atomlib.sim.twins.dryrun`: every command is logged and answered by a
simulated instrument, none is sent (:func:`dry_run_log` returns the log). For Nanonis that is
``NanonisMicroscope(NanonisClient(DryRunNanonisTransport(NanonisEmulatorCore(...))))``.

Arming
------
A real instrument receives commands only once it is **armed** by a commissioning record
(:mod:`atomlib.drivers.commissioning_record`, written by ``notebooks/commissioning.ipynb``): either
``open_backend("createc", record=path)`` or, from a dry run, :func:`arm` ``(scope, path)``, which opens the same
backend live. The driver verifies the record against what the instrument reports (read-only queries) before
anything else is sent, and refuses it when it is missing, failed, stale or disagrees. The one exception is
``commissioning=True``: live without a record, for the commissioning notebook that writes it. The emulators need
no record (they are not instruments), but verify one when given (``record=``, or :func:`arm`), which is how the
tests show that a record disagreeing with an instrument is refused.

Keyword arguments (each backend accepts only its own; an unknown one raises TypeError listing the allowed):

* all: ``species`` (species key), ``tip``, ``seed`` (the simulated sample: used by ``sim``, the emulators and
  the dry runs), ``limits`` (SafetyLimits);
* the drivers (not ``sim``): ``record`` (a commissioning record to verify), ``max_record_age_days``; the
  hardware backends live: ``commissioning`` (see "Arming");
* ``sim``: the SimulatedMicroscope options; the emulators: ``sim=`` (an existing SimulatedMicroscope);
* ``createc``: ``prog_id``; ``createc-emulator``: ``scan_polls``, ``params``, ``convention`` (of the fake
  STMAFM, :data:`~atomlib.sim.twins.createc_com.CREATEC_CONVENTIONS`);
* ``nanonis``: ``host``, ``port`` (6501), ``timeout_s``; ``nanonis-emulator``: ``host``/``port`` to bind
  (127.0.0.1, 0 = a free port), ``timeout_s``, ``scan_pixels``, ``samples_per_manipulation``, ``keep_raw``,
  ``z_channel_index`` / ``signal_names`` / ``recorded`` (where the emulated software lists Z, what it answers
  to ``Signals.NamesGet``, what the image channels are), ``signed_setpoint``, ``convention``
  (:data:`~atomlib.sim.twins.nanonis_core.NANONIS_CONVENTIONS`);
* driver options: the fields of :class:`~atomlib.drivers.createc.CreatecOptions` /
  :class:`~atomlib.drivers.nanonis.NanonisOptions` (``ramp_steps_per_decade``, ``imaging_current_A``, …).

Adding a backend
----------------
1. Write the driver as its own module in :mod:`atomlib.drivers` (wire format apart, in a module the twins
   may import): a class implementing :class:`~atomlib.instrument.Microscope` that *receives* its transport,
   with a frozen options dataclass validated in ``__post_init__``, importing only :mod:`atomlib.instrument`.
2. Optionally, a twin of the vendor interface in :mod:`atomlib.sim.twins` (imports the simulator and the
   wire-format module, never the driver).
3. Add one opener below — a function taking keyword arguments and returning the opened Microscope, checking
   its keywords with :func:`_check` — and its entry in :data:`BACKENDS` (and in :data:`DRY_RUNS` if it has a
   dry run). The CLI's ``--backend`` choices and the contract tests (``tests/test_backends.py``, over
   every entry of :data:`BACKENDS`) pick it up from there.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

from atomlib.drivers.commissioning_record import DEFAULT_MAX_AGE_DAYS
from atomlib.drivers.createc import PROG_ID, CreatecMicroscope, CreatecOptions
from atomlib.drivers.nanonis import NanonisClient, NanonisMicroscope, NanonisOptions
from atomlib.drivers.nanonis_wire import DEFAULT_PORT
from atomlib.instrument import Microscope
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.twins.createc_com import FakeCreatecCOM
from atomlib.sim.twins.dryrun import CommandLog, DryRunCOM, DryRunNanonisTransport
from atomlib.sim.twins.nanonis_core import NanonisEmulatorCore
from atomlib.sim.twins.nanonis_server import NanonisEmulator

__all__ = ["BACKENDS", "DRY_RUNS", "Opener", "arm", "command_mode", "dry_run_log", "open_backend"]

Opener = Callable[..., Microscope]
"""Opens one backend from keyword arguments (see the module docstring)."""

_SIM_OPTIONS = {"limits", "lattice", "adatoms_nm", "drift_nm_per_h", "tip_speed_nm_per_s", "hazards"}
_RECORD_OPTIONS = {"record", "max_record_age_days"}
_CREATEC_OPTIONS = {"limits", *_RECORD_OPTIONS, *(f.name for f in fields(CreatecOptions))}
_NANONIS_OPTIONS = {"limits", *_RECORD_OPTIONS, *(f.name for f in fields(NanonisOptions))}
_NANONIS_EMULATOR_OPTIONS = {
    "sim", "host", "port", "scan_pixels", "samples_per_manipulation", "keep_raw", "z_channel_index", "signal_names",
    "recorded", "signed_setpoint", "convention",
}
_OPENED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""How each open driver was opened (name, keyword arguments, dry run?), so :func:`arm` can reopen it live."""


def _no_record_in_a_dry_run(name: str, kw: dict[str, Any]) -> None:
    """A dry run sends nothing: it takes no record (arm() it with one) and needs no commissioning flag."""
    if kw.pop("record", None) is not None:
        raise ValueError(
            f"a dry run of {name!r} sends nothing and takes no commissioning record; "
            "arm(scope, record) opens the instrument live with it"
        )
    kw.pop("max_record_age_days", None)
    kw.pop("commissioning", None)  # a dry-run commissioning is a rehearsal: nothing is sent either way


def _check(name: str, kwargs: dict[str, Any], allowed: set[str]) -> None:
    """TypeError naming the keyword arguments backend ``name`` does not take, and those it does."""
    unknown = sorted(set(kwargs) - allowed)
    if unknown:
        raise TypeError(
            f"open_backend({name!r}) got unexpected keyword argument(s) {unknown}; allowed: {sorted(allowed)}"
        )


# -- openers -------------------------------------------------------------------------------------------------


def _open_sim(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("sim", kw, _SIM_OPTIONS)
    return SimulatedMicroscope(species=species, tip=tip, seed=seed, **kw)


def _open_createc(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("createc", kw, _CREATEC_OPTIONS | {"prog_id", "commissioning"})
    return CreatecMicroscope.connect(prog_id=kw.pop("prog_id", PROG_ID), species=species, **kw)


def _dry_run_createc(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("createc", kw, _CREATEC_OPTIONS | {"prog_id", "commissioning"})
    _no_record_in_a_dry_run("createc", kw)
    kw.pop("prog_id", None)  # no COM object is created
    com = DryRunCOM(FakeCreatecCOM(species=species, tip=tip, seed=seed))
    return CreatecMicroscope(com, species=species, **kw)


def _open_createc_emulator(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("createc-emulator", kw, _CREATEC_OPTIONS | {"sim", "scan_polls", "params", "convention"})
    fake = FakeCreatecCOM(
        kw.pop("sim", None),
        species=species,
        tip=tip,
        seed=seed,
        scan_polls=kw.pop("scan_polls", 2),
        params=kw.pop("params", None),
        convention=kw.pop("convention", None),
    )
    kw.setdefault("poll_interval_s", 0.0)  # the fake answers at once: no reason to sleep between polls
    return CreatecMicroscope(fake, species=species, record_backend="createc-emulator", **kw)


def _open_nanonis(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("nanonis", kw, _NANONIS_OPTIONS | {"host", "port", "timeout_s", "commissioning"})
    host = kw.pop("host", None)
    port = kw.pop("port", DEFAULT_PORT)
    return NanonisMicroscope.connect(host, port, species=species, **kw)


def _dry_run_nanonis(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("nanonis", kw, _NANONIS_OPTIONS | {"host", "port", "timeout_s", "commissioning"})
    _no_record_in_a_dry_run("nanonis", kw)
    kw.pop("host", None)  # no socket is opened
    kw.pop("port", None)
    transport = DryRunNanonisTransport(NanonisEmulatorCore(species=species, tip=tip, seed=seed))
    client = NanonisClient(transport, timeout_s=kw.pop("timeout_s", 5.0))
    return NanonisMicroscope(client, species=species, **kw)


def _open_nanonis_emulator(
    *, species: Any = "ag", tip: Any = "tip1", seed: int | None = None, **kw: Any
) -> Microscope:
    _check("nanonis-emulator", kw, _NANONIS_OPTIONS | _NANONIS_EMULATOR_OPTIONS | {"timeout_s"})
    emu_kw = {k: kw.pop(k) for k in list(kw) if k in _NANONIS_EMULATOR_OPTIONS}
    timeout_s = kw.pop("timeout_s", 5.0)
    emu = NanonisEmulator(emu_kw.pop("sim", None), species=species, tip=tip, seed=seed, **emu_kw).start()
    try:
        client = NanonisClient.connect(emu.host, emu.port, timeout_s=timeout_s)
        kw.setdefault("ramp_dwell_s", 0.0)  # nothing to settle in the emulator
        return NanonisMicroscope(client, species=species, on_close=emu.close, record_backend="nanonis-emulator", **kw)
    except BaseException:
        emu.close()
        raise


BACKENDS: dict[str, Opener] = {
    "sim": _open_sim,
    "createc": _open_createc,
    "nanonis": _open_nanonis,
    "createc-emulator": _open_createc_emulator,
    "nanonis-emulator": _open_nanonis_emulator,
}
"""Every backend by name; adding one is one entry here (see "Adding a backend")."""

DRY_RUNS: dict[str, Opener] = {
    "createc": _dry_run_createc,
    "nanonis": _dry_run_nanonis,
}
"""The hardware backends' dry runs: the same driver on a transport that logs every command and sends none."""


def open_backend(name: str, *, dry_run: bool = False, **kwargs: Any) -> Microscope:
    """Open the Microscope backend ``name`` (one of :data:`BACKENDS`); see the module docstring for kwargs.

    Examples
    --------
    >>> scope = open_backend("nanonis-emulator", tip="tip1", seed=0)   # doctest: +SKIP
    >>> scope = open_backend("createc", dry_run=True)                    # doctest: +SKIP
    >>> scope = arm(scope, "commissioning.json")                         # doctest: +SKIP
    >>> scope = open_backend("nanonis", host="192.168.1.20", port=6501,
    ...                      record="commissioning.json")                # doctest: +SKIP
    """
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; allowed: {', '.join(BACKENDS)}")
    if dry_run and name not in DRY_RUNS:
        raise ValueError(
            f"dry_run applies to the hardware backends {' and '.join(map(repr, DRY_RUNS))}, not {name!r} "
            "(which sends nothing to an instrument anyway)"
        )
    scope = (DRY_RUNS if dry_run else BACKENDS)[name](**kwargs)
    if name != "sim":
        _OPENED[scope] = (name, dict(kwargs), bool(dry_run))
    return scope


def arm(
    scope: Microscope, record: str | Path, *, max_age_days: float = DEFAULT_MAX_AGE_DAYS
) -> Microscope:
    """Arm ``scope`` with the commissioning record at ``record``: the one step from a dry run to live commands.

    A dry run (``open_backend(name, dry_run=True)``) is reopened live with the options it was opened with; the
    driver verifies the record against what the instrument reports before anything but read-only queries is
    sent, and the dry run is closed. The armed scope is returned. A record that is missing, failed, stale or
    disagrees raises :class:`~atomlib.drivers.commissioning_record.CommissioningError` and the dry run stays
    open, unarmed. An emulator scope is verified in place (and returned): that is how a record is tested
    against an emulated instrument.
    """
    if scope not in _OPENED:
        raise ValueError(f"arm() takes a driver opened with open_backend (a dry run or an emulator), not {scope!r}")
    name, kwargs, dry = _OPENED[scope]
    if not dry:
        scope.verify_commissioning(record, backend=name, max_age_days=max_age_days)
        return scope
    kwargs = {k: v for k, v in kwargs.items() if k != "commissioning"}
    live = open_backend(name, record=record, max_record_age_days=max_age_days, **kwargs)
    scope.close()
    return live


def dry_run_log(scope: Microscope) -> CommandLog:
    """The commands a dry-run backend (``open_backend(name, dry_run=True)``) would have sent, in order."""
    if isinstance(scope, CreatecMicroscope) and isinstance(scope.com, DryRunCOM):
        return scope.com.log
    if isinstance(scope, NanonisMicroscope) and isinstance(scope.client.transport, DryRunNanonisTransport):
        return scope.client.transport.log
    raise ValueError(f"{scope!r} is not a dry run; open one with open_backend(name, dry_run=True)")


def command_mode(scope: Microscope) -> str:
    """Where the commands of ``scope`` go, as the live view's indicator shows it.

    ``"DRY-RUN"``: a hardware driver on a dry-run transport (logged, none sent); ``"ARMED"``: a hardware driver
    whose commands reach an instrument: a real one, which it reaches only when armed by a verified
    commissioning record (``scope.commissioning`` holds it) or opened for commissioning, or an emulator of one;
    ``"SIMULATOR"``: the simulated microscope, which has no instrument to send to.
    """
    if isinstance(scope, CreatecMicroscope | NanonisMicroscope):
        try:
            dry_run_log(scope)
        except ValueError:
            return "ARMED"
        return "DRY-RUN"
    return "SIMULATOR"
