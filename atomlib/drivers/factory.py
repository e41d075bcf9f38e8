"""``open_backend``: one call that returns any Microscope backend by name (for the CLI, notebooks, scripts).

=================== ==========================================================================================
name                what it opens
=================== ==========================================================================================
``sim``             :class:`~atomlib.sim.microscope.SimulatedMicroscope`
``createc``         :class:`~atomlib.drivers.createc.CreatecMicroscope` on the STMAFM COM object (Windows), or
                    with ``dry_run=True`` on a logging stand-in that sends nothing
``nanonis``         :class:`~atomlib.drivers.nanonis.NanonisMicroscope` over TCP to ``host``:``port``, or with
                    ``dry_run=True`` without opening a socket
``createc-emulator`` the Createc driver on a :class:`~atomlib.drivers.emulators.FakeCreatecCOM`
``nanonis-emulator`` the Nanonis driver over loopback TCP to an :class:`~.emulators.NanonisEmulator`
                    it starts (and stops on ``close()``)
=================== ==========================================================================================

Keyword arguments (each backend accepts only its own; an unknown one raises TypeError listing the allowed):

* all: ``species`` (preset key), ``limits`` (SafetyLimits), ``dry_run`` (True only for createc / nanonis);
* simulator-backed (``sim``, the emulators, and the hardware backends' dry-run stand-ins): ``tip``, ``seed``;
  ``sim`` also the SimulatedMicroscope options, the emulators ``sim=`` (an existing SimulatedMicroscope);
* ``nanonis``: ``host``, ``port`` (6501), ``timeout_s``; ``nanonis-emulator``: ``host``/``port`` to bind
  (127.0.0.1, 0 = a free port), ``timeout_s``, ``scan_pixels``, ``samples_per_manipulation``, ``keep_raw``;
* driver options: the driver class's keyword arguments (``ramp_steps_per_decade``, ``imaging_current_A``, …).
"""

from __future__ import annotations

import inspect
from typing import Any

from atomlib.drivers.base import Microscope

__all__ = ["BACKENDS", "open_backend"]

BACKENDS = ("sim", "createc", "nanonis", "createc-emulator", "nanonis-emulator")
_SIM_OPTIONS = ("lattice", "adatoms_nm", "drift_nm_per_h", "tip_speed_nm_per_s", "hazards")


def _driver_options(cls: type, exclude: tuple[str, ...]) -> set[str]:
    params = inspect.signature(cls.__init__).parameters
    return {n for n, p in params.items() if p.kind == p.KEYWORD_ONLY and n not in exclude}


def _check(name: str, kwargs: dict[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(kwargs) - allowed)
    if unknown:
        raise TypeError(
            f"open_backend({name!r}) got unexpected keyword argument(s) {unknown}; allowed: {sorted(allowed)}"
        )


def open_backend(name: str, **kwargs: Any) -> Microscope:
    """Open the Microscope backend ``name`` (one of :data:`BACKENDS`); see the module docstring for kwargs.

    Examples
    --------
    >>> scope = open_backend("nanonis-emulator", tip="tip1", seed=0)   # doctest: +SKIP
    >>> scope = open_backend("nanonis", host="192.168.1.20", port=6501)  # doctest: +SKIP
    >>> scope = open_backend("createc", dry_run=True)                    # doctest: +SKIP
    """
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; allowed: {', '.join(BACKENDS)}")
    kw = dict(kwargs)
    dry_run = bool(kw.pop("dry_run", False))
    if dry_run and name not in ("createc", "nanonis"):
        raise ValueError(
            f"dry_run applies to the hardware backends 'createc' and 'nanonis', not {name!r} "
            "(which sends nothing to an instrument anyway)"
        )
    species = kw.pop("species", "ag")
    tip = kw.pop("tip", "tip1")
    seed = kw.pop("seed", None)

    if name == "sim":
        from atomlib.sim.microscope import SimulatedMicroscope

        _check(name, kw, {"limits", *_SIM_OPTIONS})
        return SimulatedMicroscope(species=species, tip=tip, seed=seed, **kw)

    if name in ("createc", "createc-emulator"):
        from atomlib.drivers.createc import CreatecMicroscope

        driver_opts = _driver_options(CreatecMicroscope, ("species", "dry_run_log"))
        if name == "createc":
            _check(name, kw, driver_opts | {"prog_id"})
            return CreatecMicroscope.connect(dry_run=dry_run, species=species, tip=tip, seed=seed, **kw)
        from atomlib.drivers.emulators import FakeCreatecCOM

        _check(name, kw, driver_opts | {"sim", "scan_polls", "params"})
        fake = FakeCreatecCOM(
            kw.pop("sim", None),
            species=species,
            tip=tip,
            seed=seed,
            scan_polls=kw.pop("scan_polls", 2),
            params=kw.pop("params", None),
        )
        kw.setdefault("poll_interval_s", 0.0)  # the fake answers at once: no reason to sleep between polls
        return CreatecMicroscope(fake, species=species, **kw)

    from atomlib.drivers.nanonis import DEFAULT_PORT, NanonisClient, NanonisMicroscope

    driver_opts = _driver_options(NanonisMicroscope, ("species", "dry_run_log", "on_close"))
    if name == "nanonis":
        _check(name, kw, driver_opts | {"host", "port", "timeout_s"})
        host = kw.pop("host", None)
        port = kw.pop("port", DEFAULT_PORT)
        return NanonisMicroscope.connect(
            host, port, dry_run=dry_run, species=species, tip=tip, seed=seed, **kw
        )

    from atomlib.drivers.emulators import NanonisEmulator

    emulator_opts = {"sim", "host", "port", "scan_pixels", "samples_per_manipulation", "keep_raw"}
    _check(name, kw, driver_opts | emulator_opts | {"timeout_s"})
    emu_kw = {k: kw.pop(k) for k in list(kw) if k in emulator_opts}
    if "z_channel_index" in kw:
        emu_kw["z_channel_index"] = kw["z_channel_index"]
    timeout_s = kw.pop("timeout_s", 5.0)
    emu = NanonisEmulator(emu_kw.pop("sim", None), species=species, tip=tip, seed=seed, **emu_kw).start()
    try:
        client = NanonisClient.connect(emu.host, emu.port, timeout_s=timeout_s)
        kw.setdefault("ramp_dwell_s", 0.0)  # nothing to settle in the emulator
        scope = NanonisMicroscope(client, species=species, on_close=emu.close, **kw)
    except BaseException:
        emu.close()
        raise
    scope.emulator = (
        emu  # for tests and rehearsals: the emulated instrument (and its simulator) behind the driver
    )
    return scope
