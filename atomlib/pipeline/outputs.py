"""Stage output folders: emptied before a run, but only when what they hold is atomlib's own output.

:func:`fresh_dir` writes a marker file (:data:`MARKER`) into every folder it prepares. A later run empties a folder
only when it carries the marker, is empty, or (folders written before the marker existed) holds nothing but files
and folders named as atomlib's stages write them; anything else — a folder with foreign files, ``.``, ``~``,
``/``, a project root or a folder above the current one — is refused naming the folder, and nothing is deleted.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

__all__ = ["MARKER", "OutputFolderError", "fresh_dir"]

MARKER = ".atomlib-output"
"""The marker file of a folder atomlib prepared as a command's output."""

# Names of what the stages (ingest, train, train_many's runs) and the episode log write, for unmarked folders
# written before the marker: files and folders anywhere in the tree.
_OWN_FILES = re.compile(r"(traces\.npz|ingest\.json|train\.json|run\.json|checkpoint\.pt|agent_[A-Za-z0-9_]+\.pt"
                        r"|ep-[0-9]{8}\.(parquet|npz)|\..+\.tmp-[0-9]+-[0-9]+)")
_OWN_DIRS = re.compile(r"(episodes|run|log|rows|traces|superseded|[0-9]+)")
_PROJECT_FILES = ("pyproject.toml", "dvc.yaml", ".git", "setup.py", ".dvc")


class OutputFolderError(ValueError):
    """An output folder holds something atomlib did not write, or is a folder that must never be emptied."""


def _only_own_output(root: Path) -> bool:
    """Whether every entry under ``root`` is named as atomlib's stages write them (no symlinks)."""
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        d = Path(dirpath)
        for name in dirnames:
            if (d / name).is_symlink() or not _OWN_DIRS.fullmatch(name):
                return False
        for name in filenames:
            if (d / name).is_symlink() or not _OWN_FILES.fullmatch(name):
                return False
    return True


def _refuse_special(p: Path) -> None:
    real = p.resolve()
    cwd = Path.cwd().resolve()
    home = Path.home().resolve()
    if real == Path(real.anchor) or real == home or real == cwd or real in cwd.parents:
        raise OutputFolderError(f"output folder {str(p)!r} is {real} (the root, the home folder, the current "
                                "folder or one above it); name a new or an earlier output folder instead")
    if any((real / name).exists() for name in _PROJECT_FILES):
        raise OutputFolderError(f"output folder {str(p)!r} is a project root ({real}); name a sub-folder instead")


def fresh_dir(path: str | os.PathLike) -> Path:
    """An empty folder at ``path`` holding only :data:`MARKER` (a command's own output folder).

    An existing folder is emptied only when it carries the marker, is empty, or holds only what atomlib's stages
    write; otherwise :class:`OutputFolderError` names it and nothing is deleted.
    """
    p = Path(path).expanduser()
    if p.is_symlink() or (p.exists() and not p.is_dir()):
        raise OutputFolderError(f"output folder {str(p)!r} exists and is not a folder (or is a symlink); "
                                "nothing was deleted")
    if p.exists():
        _refuse_special(p)
        if any(p.iterdir()):
            if not ((p / MARKER).is_file() or _only_own_output(p)):
                raise OutputFolderError(
                    f"output folder {str(p)!r} holds files atomlib did not write (no {MARKER} marker); nothing was "
                    "deleted: empty it yourself or name another folder")
            shutil.rmtree(p)
    p.mkdir(parents=True, exist_ok=True)
    (p / MARKER).write_text("atomlib output folder: emptied by the command that writes it\n")
    return p
