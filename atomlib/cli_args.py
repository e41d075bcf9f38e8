"""The command line's argument types: each checks one option's value and says what is allowed (argparse shows
the message as the usage error, exit 2)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from atomlib.sim.presets import TIP_NAMES_HELP, TIP_PRESETS, check_tip_name

__all__ = ["MAX_HIDDEN", "TIP_CHOICES", "TIP_HELP", "bounded_int", "comma_list", "fraction", "int_list",
           "is_checkpoint", "json_list", "port_int", "positive_int", "seed_int", "tip_name"]


TIP_CHOICES = sorted(TIP_PRESETS) + ["random"]
"""The named tips of ``--tip`` (it also takes ``prior:K``, :func:`tip_name`)."""


def tip_name(text: str) -> str:
    """The argparse type of ``--tip``: a preset, ``random``, or ``prior:K`` (K ≥ 0), canonical."""
    try:
        return check_tip_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


TIP_HELP = f"simulated tip condition: {TIP_NAMES_HELP}"


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def bounded_int(lo: int, hi: int, what: str):
    """An argparse type: an integer in [lo, hi]; the message states the range."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} (an integer in [{lo}, {hi}]), got {text[:40]!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} (an integer in [{lo}, {hi}]), got {v}")
        return v
    return parse


seed_int = bounded_int(0, 2**63 - 1, "a seed")


port_int = bounded_int(1, 65535, "a TCP port")


MAX_HIDDEN = 8192
"""Widest hidden layer the CLI accepts (a 64-wide layer is the recommended one, 256 the paper's)."""


def int_list(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text[:40]!r}") from None
    if not out or min(out) < 1 or max(out) > MAX_HIDDEN:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers in [1, {MAX_HIDDEN}], got {text[:40]!r}")
    return out


def fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text[:40]!r}") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {v}")
    return v


def field_values(items: Any, flag: str = "--set") -> dict[str, Any]:
    """``FIELD=VALUE`` items (VALUE in JSON) as a dict, for ``--set`` and options like it; ValueError naming the
    item and what is allowed otherwise. Which fields exist is the caller's check."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"{flag} {item!r}: expected FIELD=VALUE (a SACConfig field, VALUE in JSON), "
                             "e.g. reexplore_drop=0.3")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"{flag} {item!r}: VALUE must be JSON (numbers, true/false, \"text\", [lists])") from None
    return out


def json_list(text: str) -> tuple[str, list[Any]]:
    """``FIELD=[v1, v2, ...]`` (JSON) of ``--grid``."""
    key, sep, value = text.partition("=")
    try:
        values = json.loads(value) if sep else None
    except json.JSONDecodeError:
        values = None
    if not key.strip() or not isinstance(values, list) or not values:
        raise argparse.ArgumentTypeError(f"--grid {text[:80]!r}: expected FIELD=[JSON values], e.g. "
                                         "learning_rate=[0.001,0.0003]")
    return key.strip(), values


def comma_list(parse):
    """An argparse type: comma-separated items, each through ``parse``."""
    def items(text: str) -> list:
        out = [parse(x.strip()) for x in text.split(",") if x.strip()]
        if not out:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text[:40]!r}")
        return out
    return items


def is_checkpoint(text: str) -> bool:
    p = Path(text)
    return p.is_dir() or p.is_file()  # a FIFO or device is neither: refused, never opened
