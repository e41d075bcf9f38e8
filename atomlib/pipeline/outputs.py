"""Stage output folders."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["fresh_dir"]


def fresh_dir(path: str | os.PathLike) -> Path:
    """An empty folder at ``path`` (a stage's own output folder: whatever a previous run left is removed)."""
    p = Path(path)
    if p.exists():
        shutil.rmtree(p)
    p.mkdir(parents=True)
    return p
