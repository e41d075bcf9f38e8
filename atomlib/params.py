"""params.yaml: loading, validation (unknown keys, types, ranges) and the CI budget.

Every pipeline notebook gets its parameters from its section of params.yaml; this module checks the whole
file first so that a typo fails before any stage does work, naming the key.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from atomlib.sim.presets import TIP_PRESETS, parse_tip_schedule

# section -> key -> (type, low, high) ; low/high None = unbounded; for str the third item lists allowed values
SCHEMA: dict[str, dict[str, tuple]] = {
    "base": {
        "seed": (int, 0, 2**31 - 1),
        "budget": (str, ("full", "ci")),
        "ci_scale": (float, 1e-4, 1.0),
    },
    "ingest": {
        "published_path": (str, None),
        "n_traces": (int, 20, 10**7),
        "tips": (str, "tips"),
    },
    "classifier": {
        "epochs": (int, 1, 1000),
        "test_fraction": (float, 0.01, 0.9),
        "channels": (int, 1, 256),
    },
    "train": {
        "tip_schedule": (str, "schedule"),
        "episodes": (int, 1, 10**7),
        "scan_policy": (str, ("classifier", "always")),
        "random_scan_prob": (float, 0.0, 1.0),
    },
    "baseline": {
        "tips": (str, "tips"),
        "episodes": (int, 1, 10**7),
        "seeds": (int, 1, 100),
        "tune_episodes": (int, 10, 10**6),
        "rl_episodes": (int, 1, 10**7),
    },
    "sites": {
        "window_nm": (float, 0.2, 5.0),
        "bandwidth_nm": (float, 0.001, 0.5),
    },
    "kagome": {
        "design": (str, ("kagome42", "kagome_unit", "honeycomb", "lieb", "line", "ring")),
        "agent_tip": (str, "tip"),
        "seeds": (int, 1, 100),
    },
    "supplement": {
        "co_episodes": (int, 1, 10**7),
        "alt_episodes": (int, 1, 10**7),
        "alt_weight": (float, 0.0, 100.0),
        "alt_tip": (str, "tip"),
    },
}

_TIPS = tuple(TIP_PRESETS)
"""Tip names a stage parameter may name: the simulator's presets, defined once in :mod:`atomlib.sim.presets`."""


def _check_text(name: str, value: str, kind: Any) -> None:
    """String values with a structure: a tip, a comma-separated tip list, a tip schedule ``EP:TIP,...``."""
    if kind is None:
        return
    if kind == "tip":
        if value not in _TIPS:
            raise ParamsError(f"params.yaml: {name}={value!r} is not one of {list(_TIPS)}")
    elif kind == "tips":
        items = [t.strip() for t in value.split(",") if t.strip()]
        bad = [t for t in items if t not in _TIPS]
        if not items or bad:
            raise ParamsError(f"params.yaml: {name}={value!r} must list tips from {list(_TIPS)}, comma-separated")
    elif kind == "schedule":
        try:
            parse_tip_schedule(value, allowed=_TIPS)
        except ValueError as exc:
            raise ParamsError(f"params.yaml: {name}={value!r} is not a tip schedule 'EP:TIP,...': {exc}") from None
    elif value not in kind:
        raise ParamsError(f"params.yaml: {name}={value!r} is not one of {list(kind)}")


class ParamsError(ValueError):
    """params.yaml is malformed; the message names the key."""


def validate(params: dict[str, Any]) -> dict[str, Any]:
    """Check every section and key against :data:`SCHEMA`; returns the params unchanged or raises ParamsError."""
    if not isinstance(params, dict):
        raise ParamsError(f"params.yaml must be a mapping of sections, got {type(params).__name__}")
    for section, body in params.items():
        if section not in SCHEMA:
            raise ParamsError(f"params.yaml: unknown section {section!r}; allowed: {sorted(SCHEMA)}")
        if not isinstance(body, dict):
            raise ParamsError(f"params.yaml: section {section!r} must be a mapping")
        for key, value in body.items():
            if key not in SCHEMA[section]:
                raise ParamsError(f"params.yaml: unknown key {section}.{key}; allowed: {sorted(SCHEMA[section])}")
            spec = SCHEMA[section][key]
            typ = spec[0]
            name = f"{section}.{key}"
            if typ is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise ParamsError(f"params.yaml: {name} must be an integer, got {value!r}")
            if typ is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
                raise ParamsError(f"params.yaml: {name} must be a number, got {value!r}")
            if typ is str:
                if not isinstance(value, str):
                    raise ParamsError(f"params.yaml: {name} must be a string, got {value!r}")
                _check_text(name, value, spec[1])
            elif len(spec) == 3:
                lo, hi = spec[1], spec[2]
                if (lo is not None and value < lo) or (hi is not None and value > hi):
                    raise ParamsError(f"params.yaml: {name}={value!r} is outside [{lo}, {hi}]")
    for section, keys in SCHEMA.items():
        missing = sorted(set(keys) - set(params.get(section, {})))
        if section in params and missing:
            raise ParamsError(f"params.yaml: section {section!r} lacks keys {missing}")
    return params


def load(path: str | Path = "params.yaml") -> dict[str, Any]:
    """Read and validate params.yaml."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ParamsError(f"{p} not found") from None
    except yaml.YAMLError as exc:
        raise ParamsError(f"{p} is not valid YAML: {exc}") from None
    return validate(data)


def scaled(n: int, budget: str, ci_scale: float, minimum: int = 1) -> int:
    """``n`` for the full budget; ``max(minimum, round(n·ci_scale))`` for the CI budget."""
    if budget == "full":
        return int(n)
    if budget == "ci":
        return max(int(minimum), int(round(n * ci_scale)))
    raise ParamsError(f"budget must be 'full' or 'ci', got {budget!r}")


def main(argv: list[str] | None = None) -> int:
    """``python -m atomlib.params [params.yaml]``: validate, print nothing on success, exit 2 naming the key."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    try:
        load(args[0] if args else "params.yaml")
    except ParamsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
