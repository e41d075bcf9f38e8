"""The commissioning record: what a commissioning at an instrument found, read and verified by the drivers.

The commissioning notebook (``notebooks/commissioning.ipynb``, logic in :mod:`atomlib.commissioning`) checks
every convention the drivers rely on at a new instrument and writes one JSON file. A driver verifies it before it
is armed (:meth:`Commissioned.verify_commissioning`, called by the drivers' ``connect()`` and by
:func:`atomlib.backends.arm`) and refuses when the record is

* missing, unreadable or malformed (the error names the file and the field);
* a failed commissioning (``passed`` false: a commissioning that fails overwrites an older passing record, so the
  instrument cannot be armed on conventions it no longer follows);
* made for another backend or driver, or in a dry run (it describes the simulated instrument of the dry run);
* **stale**: older than ``max_age_days`` (default :data:`DEFAULT_MAX_AGE_DAYS`), dated in the future, made under
  another record schema, or under driver conventions that have changed since (the code assumes something else
  now), or the instrument reports settings other than those recorded (piezo constants, gains, the signal list:
  a changed calibration or another instrument/software setup behind the same address);
* in disagreement with the driver's own configuration (``conventions``, e.g. the Nanonis Z channel name).

Neither vendor interface as used here (HARDWARE.md) has a command for a serial number or a software version, so
the identity of an instrument is what it reports of itself: its calibration (Createc) or its signal list
(Nanonis), compared exactly; a different instrument or software set-up shows up there.

This module lives in :mod:`atomlib.drivers` and imports only the standard library, so both drivers can read
the record without depending on the commissioning code above them; the record is written (atomically) by
:mod:`atomlib.commissioning`.

Schema (:data:`SCHEMA`), every field required::

    schema        "atomlib-commissioning/1"
    backend       the atomlib backend name it was made on ("createc", "nanonis-emulator", ...)
    driver        "createc" | "nanonis"
    dry_run       true when made in a dry run (never arms anything)
    created_utc   ISO 8601 time with its UTC offset
    species       the species preset in use
    settings      {name: number | string | list}: the instrument's settings at commissioning (compared)
    conventions   {name: value}: the driver's conventions and configuration the checks confirmed (compared)
    checks        [{"name": str, "status": "PASS" | "FAIL" | "SKIP", "saw": str}]
    passed        true exactly when no check has status FAIL
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "DEFAULT_MAX_AGE_DAYS",
    "SCHEMA",
    "STATUSES",
    "Commissioned",
    "CommissioningError",
    "read_record",
    "verify_record",
]

SCHEMA = "atomlib-commissioning/1"
DEFAULT_MAX_AGE_DAYS = 30.0
"""A record older than this is stale: piezo constants creep with temperature cycles, tips and samples change."""
STATUSES = ("PASS", "FAIL", "SKIP")
_MAX_BYTES = 1 << 20
_FIELDS: dict[str, type | tuple[type, ...]] = {
    "schema": str,
    "backend": str,
    "driver": str,
    "dry_run": bool,
    "created_utc": str,
    "species": str,
    "settings": dict,
    "conventions": dict,
    "checks": list,
    "passed": bool,
}


class CommissioningError(RuntimeError):
    """The commissioning record is missing, malformed, failed, stale, or disagrees with the instrument."""


def _fail(path: Path, msg: str) -> CommissioningError:
    return CommissioningError(f"commissioning record {path}: {msg}")


def read_record(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a commissioning record strictly; CommissioningError naming the file and the field."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise CommissioningError(
            f"no commissioning record at {path}: run notebooks/commissioning.ipynb at this instrument first "
            "(it writes the record), then arm with it"
        ) from None
    if not stat.S_ISREG(st.st_mode) or st.st_size > _MAX_BYTES:
        raise _fail(path, f"not a regular file of at most {_MAX_BYTES} bytes")
    try:
        rec = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail(path, f"not valid UTF-8 JSON ({exc})") from None
    if not isinstance(rec, dict):
        raise _fail(path, f"must hold a JSON object, holds {type(rec).__name__}")
    missing = [k for k in _FIELDS if k not in rec]
    if missing:
        raise _fail(path, f"field(s) {missing} missing; a record has {list(_FIELDS)}")
    for key, kind in _FIELDS.items():
        if not isinstance(rec[key], kind):
            raise _fail(path, f"field {key!r} must be a JSON {kind.__name__}, got {rec[key]!r}")
    if rec["schema"] != SCHEMA:
        raise _fail(path, f"field 'schema' is {rec['schema']!r}; this atomlib reads {SCHEMA!r} (commission again)")
    for i, check in enumerate(rec["checks"]):
        where = f"field 'checks[{i}]'"
        if not isinstance(check, dict) or set(check) != {"name", "status", "saw"}:
            raise _fail(path, f"{where} must be an object with name, status and saw, got {check!r}")
        if check["status"] not in STATUSES:
            raise _fail(path, f"{where}.status is {check['status']!r}; allowed: {list(STATUSES)}")
    failed = [c["name"] for c in rec["checks"] if c["status"] == "FAIL"]
    if rec["passed"] != (not failed):
        raise _fail(path, f"field 'passed' is {rec['passed']} but the failed checks are {failed}")
    try:
        created = dt.datetime.fromisoformat(rec["created_utc"])
    except ValueError:
        created = None
    if created is None or created.utcoffset() is None:
        raise _fail(path, f"field 'created_utc' must be an ISO 8601 time with its UTC offset, got "
                          f"{rec['created_utc']!r}")
    rec["created"] = created
    return rec


def _same(a: Any, b: Any) -> bool:
    """Equal settings: numbers to 1e-9 relative (they went through text), everything else exactly."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "…"


def _differences(recorded: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """``"key: <now> now, <recorded> in the record"`` for each key that differs (or is on one side only)."""
    return [
        f"{key}: {_show(now.get(key, '(absent)'))} now, {_show(recorded.get(key, '(absent)'))} in the record"
        for key in sorted(set(recorded) | set(now))
        if key not in now or key not in recorded or not _same(recorded[key], now[key])
    ]


def verify_record(
    path: str | os.PathLike,
    *,
    driver: str,
    backend: str,
    settings: Mapping[str, Any],
    conventions: Mapping[str, Any],
    max_age_days: float = DEFAULT_MAX_AGE_DAYS,
    now: dt.datetime | None = None,
) -> dict[str, Any]:
    """The record at ``path`` if it may arm ``driver`` on ``backend`` as the instrument reports itself now.

    ``settings`` are what the instrument reports now and ``conventions`` what the driver is configured to
    assume; both must equal the record's. Raises CommissioningError saying which rule refused it (module
    docstring), naming the file and the field.
    """
    if not (isinstance(max_age_days, int | float) and math.isfinite(max_age_days) and max_age_days > 0):
        raise ValueError(f"max_age_days must be a positive number of days, got {max_age_days!r}")
    path = Path(path)
    rec = read_record(path)
    if rec["driver"] != driver or rec["backend"] != backend:
        raise _fail(path, f"made for backend {rec['backend']!r} (driver {rec['driver']!r}), not for "
                          f"{backend!r} (driver {driver!r})")
    if rec["dry_run"]:
        raise _fail(path, "made in a dry run: it describes the dry run's simulated instrument, not this one; "
                          "commission the instrument itself")
    if not rec["passed"]:
        failed = [f"{c['name']} ({c['saw']})" for c in rec["checks"] if c["status"] == "FAIL"]
        raise _fail(path, "the commissioning failed: " + "; ".join(failed) + ". Fix what failed (README, 'At the "
                          "microscope') and commission again")
    now = now or dt.datetime.now(dt.UTC)
    age_days = (now - rec["created"]).total_seconds() / 86400.0
    if age_days < -1.0 / 24:
        raise _fail(path, f"field 'created_utc' {rec['created_utc']} lies in the future; is this PC's clock right?")
    if age_days > max_age_days:
        raise _fail(path, f"stale: made {age_days:.1f} days ago (created_utc {rec['created_utc']}), more than "
                          f"max_age_days={max_age_days}; commission again")
    changed = _differences(rec["conventions"], conventions)
    if changed:
        raise _fail(path, "the driver's conventions differ from those commissioned (field 'conventions'): "
                          + "; ".join(changed) + "; commission again with this configuration")
    changed = _differences(rec["settings"], settings)
    if changed:
        raise _fail(path, "stale: the instrument's settings changed since commissioning (field 'settings'): "
                          + "; ".join(changed) + "; commission again")
    return rec


class Commissioned:
    """What a driver needs to be verified against a commissioning record (mixed into both drivers).

    A driver defines ``DRIVER`` (its name in the record), :meth:`instrument_settings` (read-only queries of
    the instrument's own settings, compared with the record) and :meth:`conventions` (what it assumes).
    ``commissioning`` holds the verified record, None until :meth:`verify_commissioning` passed.
    """

    DRIVER = ""
    commissioning: dict[str, Any] | None = None

    def instrument_settings(self) -> dict[str, Any]:
        """The instrument's own settings that a commissioning holds for (read-only queries)."""
        raise NotImplementedError

    def conventions(self) -> dict[str, Any]:
        """The conventions and configuration the driver relies on."""
        raise NotImplementedError

    def verify_commissioning(
        self, path: str | os.PathLike, *, backend: str | None = None, max_age_days: float = DEFAULT_MAX_AGE_DAYS
    ) -> dict[str, Any]:
        """Verify the record at ``path`` against what the instrument reports now (:func:`verify_record`); on
        success it is kept in ``commissioning`` and returned. ``backend`` defaults to the driver's name."""
        rec = verify_record(
            path,
            driver=self.DRIVER,
            backend=backend or self.DRIVER,
            settings=self.instrument_settings(),
            conventions=self.conventions(),
            max_age_days=max_age_days,
        )
        self.commissioning = rec
        return rec


def check_can_arm(record: str | os.PathLike | None, commissioning: bool, instrument: str) -> None:
    """The gate of a driver's ``connect()``, before the instrument is touched: a live ``instrument`` needs a
    commissioning record (read and checked here, so a missing or malformed one is refused as such), unless
    ``commissioning`` (the notebook that writes the record) connects without one."""
    if record is None and not commissioning:
        raise CommissioningError(
            f"refusing to arm a {instrument} instrument without a commissioning record: run "
            "notebooks/commissioning.ipynb at it, then connect with record=<its JSON file>"
        )
    if record is not None:
        read_record(record)
