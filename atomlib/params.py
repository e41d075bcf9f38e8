"""params.yaml: loading, validation (unknown keys, types, ranges) and the CI budget.

Every pipeline notebook gets its parameters from its section of params.yaml; this module checks the whole
file first so that a typo fails before any stage does work, naming the key. The file is read strictly: a regular
UTF-8 file of at most :data:`PARAMS_MAX_BYTES`, no duplicate keys (DVC refuses them too), at most
:data:`MAX_ALIASES` YAML aliases (no "billion laughs"), no control characters in string values.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from atomlib.data.safeload import UnsafeFileError, read_regular_file
from atomlib.sim.presets import TIP_PRESETS, parse_tip_schedule

PARAMS_MAX_BYTES = 2**20
"""Largest params file read (bytes)."""
MAX_ALIASES = 100
"""Most YAML alias references (``*name``) a params file may use."""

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
        "seeds": (int, 1, 100),
    },
    "train": {
        "tip_schedule": (str, "schedule"),
        "episodes": (int, 1, 10**7),
        "scan_policy": (str, ("classifier", "always")),
        "random_scan_prob": (float, 0.0, 1.0),
        "seeds": (int, 1, 100),
    },
    "baseline": {
        "tips": (str, "tips"),
        "episodes": (int, 1, 10**7),
        "seeds": (int, 1, 100),
        "tune_episodes": (int, 10, 10**6),
        "rl_episodes": (int, 1, 10**7),
    },
    "pretrain": {
        "episodes": (int, 1, 20_000),
        "tip_every": (int, 1, 10_000),
        "context": (int, 1, 64),
        "unseen_from": (int, 0, 10**9),
        "unseen_tips": (int, 1, 1000),
        "tips": (str, "tips"),
        "finetune_episodes": (int, 1, 10_000),
        "eval_episodes": (int, 1, 10**6),
        "tune_episodes": (int, 10, 10**6),
        "seeds": (int, 1, 100),
    },
    "sites": {
        "window_nm": (float, 0.2, 5.0),
        "bandwidth_nm": (float, 0.001, 0.5),
    },
    "kagome": {
        "design": (str, ("kagome42", "kagome_unit", "honeycomb", "lieb", "line", "ring")),
        "agent": (str, ("train", "pretrain")),
        "agent_tip": (str, "tip"),
        "seeds": (int, 1, 100),
        "manipulation_min": (float, 0.0, 60.0),
        "scan_min": (float, 0.0, 60.0),
    },
    "supplement": {
        "co_episodes": (int, 1, 10**7),
        "alt_episodes": (int, 1, 10**7),
        "seeds": (int, 1, 100),
        "alt_weight": (float, 0.0, 100.0),
        "alt_tip": (str, "tip"),
        "fidelity_tips": (str, "tips"),
        "fidelity_traces": (int, 2, 10**7),
        "fidelity_epochs": (int, 1, 1000),
    },
    "report": {
        "committed_ref": (str, None),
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
            raise ParamsError(f"params.yaml: {name}={_short(value)} is not one of {list(_TIPS)}")
    elif kind == "tips":
        items = [t.strip() for t in value.split(",") if t.strip()]
        bad = [t for t in items if t not in _TIPS]
        if not items or bad:
            raise ParamsError(f"params.yaml: {name}={_short(value)} must list tips from {list(_TIPS)}, comma-separated")
    elif kind == "schedule":
        try:
            parse_tip_schedule(value, allowed=_TIPS)
        except ValueError as exc:
            raise ParamsError(f"params.yaml: {name}={_short(value)} is not a tip schedule 'EP:TIP,...': {exc}") from None
    elif value not in kind:
        raise ParamsError(f"params.yaml: {name}={_short(value)} is not one of {list(kind)}")


class ParamsError(ValueError):
    """params.yaml is malformed; the message names the key."""


def _short(value: Any) -> str:
    """``repr(value)`` cut to 80 characters, without building the repr of a large container."""
    if isinstance(value, (list, dict, tuple, set)):
        return f"a {type(value).__name__} of {len(value)} items"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


class _StrictLoader(yaml.SafeLoader):
    """YAML's safe loader refusing duplicate mapping keys and more than :data:`MAX_ALIASES` aliases."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self.aliases = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            self.aliases += 1
            if self.aliases > MAX_ALIASES:
                mark = self.peek_event().start_mark
                raise ParamsError(f"more than {MAX_ALIASES} YAML aliases (line {mark.line + 1}); "
                                  "params files need none")
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                if isinstance(key, (str, int, float, bool)) or key is None:
                    if key in seen:
                        raise ParamsError(f"duplicate key {_short(key)} (line {key_node.start_mark.line + 1}); "
                                          "each key may appear once (DVC refuses duplicates too)")
                    seen.add(key)
        return super().construct_mapping(node, deep)


def validate(params: dict[str, Any]) -> dict[str, Any]:
    """Check every section and key against :data:`SCHEMA`; returns the params unchanged or raises ParamsError."""
    if not isinstance(params, dict):
        raise ParamsError(f"params.yaml must be a mapping of sections, got {type(params).__name__}")
    for section, body in params.items():
        if section not in SCHEMA:
            raise ParamsError(f"params.yaml: unknown section {_short(section)}; allowed: {sorted(SCHEMA)}")
        if not isinstance(body, dict):
            raise ParamsError(f"params.yaml: section {_short(section)} must be a mapping")
        for key, value in body.items():
            if key not in SCHEMA[section]:
                raise ParamsError(f"params.yaml: unknown key {section}.{str(key)[:80]}; allowed: {sorted(SCHEMA[section])}")
            spec = SCHEMA[section][key]
            typ = spec[0]
            name = f"{section}.{key}"
            if typ is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise ParamsError(f"params.yaml: {name} must be an integer, got {_short(value)}")
            if typ is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
                raise ParamsError(f"params.yaml: {name} must be a number, got {_short(value)}")
            if typ is str:
                if not isinstance(value, str):
                    raise ParamsError(f"params.yaml: {name} must be a string, got {_short(value)}")
                if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in value):
                    raise ParamsError(f"params.yaml: {name} holds control characters ({_short(value)}); "
                                      "allowed: printable text")
                _check_text(name, value, spec[1])
            elif len(spec) == 3:
                lo, hi = spec[1], spec[2]
                if (lo is not None and value < lo) or (hi is not None and value > hi):
                    raise ParamsError(f"params.yaml: {name}={_short(value)} is outside [{lo}, {hi}]")
    for section, keys in SCHEMA.items():
        missing = sorted(set(keys) - set(params.get(section, {})))
        if section in params and missing:
            raise ParamsError(f"params.yaml: section {section!r} lacks keys {missing}")
    return params


def load(path: str | Path = "params.yaml") -> dict[str, Any]:
    """Read and validate params.yaml."""
    p = Path(path)
    try:
        text = read_regular_file(p, PARAMS_MAX_BYTES, "params file").decode("utf-8")
    except FileNotFoundError:
        raise ParamsError(f"{p} not found") from None
    except UnicodeDecodeError as exc:
        raise ParamsError(f"{p} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except (UnsafeFileError, OSError) as exc:
        raise ParamsError(str(exc)) from None
    try:
        data = yaml.load(text, Loader=_StrictLoader)
    except ParamsError as exc:
        raise ParamsError(f"{p}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ParamsError(f"{p} is not valid YAML: {str(exc)[:300]}") from None
    except RecursionError:
        raise ParamsError(f"{p} nests too deeply to be a params file") from None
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
