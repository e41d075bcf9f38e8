"""The import-linter contracts of pyproject.toml (atomlib's layers, the simulator/driver separation, no import
cycle anywhere) hold, and they can fail."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> str:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    if exe is None:
        pytest.fail("lint-imports (import-linter, in environment.lock) is not installed")
    return exe


def _run(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess:
    env = {"PATH": str(Path(sys.executable).parent), "PYTHONPATH": str(pythonpath), "HOME": str(cwd)}
    return subprocess.run([_lint_imports(), "--no-cache"], check=False, cwd=cwd, env=env, capture_output=True,
                          text=True,
                          timeout=300)


def test_import_contracts_are_kept():
    out = _run(ROOT, ROOT)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


def test_a_lower_layer_importing_a_higher_one_breaks_the_contract(tmp_path):
    """A function-level import in the lattice (the lowest layer) of the simulator breaks both the layers and the
    acyclicity contract: the check is not vacuous."""
    shutil.copytree(ROOT / "atomlib", tmp_path / "atomlib", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    lat = tmp_path / "atomlib" / "lattice.py"
    lat.write_text(lat.read_text() + "\n\ndef _sneaky():\n    from atomlib.sim import microscope  # noqa: F401\n")
    out = _run(tmp_path, tmp_path)
    assert out.returncode != 0
    assert "atomlib.lattice is not allowed to import atomlib.sim" in out.stdout
