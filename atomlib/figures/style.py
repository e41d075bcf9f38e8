"""What every figure shares: saving (PNG + PDF, atomically) and the metrics JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt

from atomlib.data.store import atomic_write, write_json


def save_figure(fig: plt.Figure, stem: str) -> list[str]:
    """Save ``fig`` as ``stem.png`` and ``stem.pdf`` (atomically: temp file, then rename); returns the paths."""
    out = []
    for ext in ("png", "pdf"):
        path = Path(f"{stem}.{ext}")
        path.parent.mkdir(parents=True, exist_ok=True)
        # tight bounding box: titles and colourbars of equal-aspect panels are never clipped
        atomic_write(path, lambda f, ext=ext: fig.savefig(f, format=ext, dpi=150, bbox_inches="tight",
                                                          pad_inches=0.05), durable=False)
        out.append(str(path))
    plt.close(fig)
    return out


def write_json_atomic(obj: Any, path: str) -> None:
    """Write JSON to ``path`` through a temporary file and a rename (sorted keys, indent 2)."""
    write_json(path, obj, indent=2, sort_keys=True, durable=False)
