"""Each pipeline notebook runs under papermill with tiny parameters (the kernel `make` registers)."""

import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pm = pytest.importorskip("papermill")

TINY = {
    "04_baseline": {"tips": "tip2", "episodes": 20, "seeds": 1, "tune_episodes": 20, "budget": "full"},
}


def _kernel() -> str:
    from jupyter_client.kernelspec import KernelSpecManager

    names = KernelSpecManager().find_kernel_specs()
    return "atomlib" if "atomlib" in names else "python3"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TINY))
def test_notebook_runs_with_tiny_parameters(name, tmp_path, monkeypatch):
    src = ROOT / "notebooks" / f"{name}.ipynb"
    shutil.copy(src, tmp_path / src.name)
    monkeypatch.chdir(tmp_path)
    pm.execute_notebook(src.name, f"out_{src.name}", parameters=TINY[name], kernel_name=_kernel(), progress_bar=False,
                        cwd=str(tmp_path))
    metrics = json.loads((tmp_path / "metrics" / "baseline.json").read_text())
    assert set(metrics["baseline_success"]) == {"tip2"}
    assert (tmp_path / "figures" / "fig2d_baseline.png").stat().st_size > 1000
    assert (tmp_path / "figures" / "fig2d_baseline.pdf").stat().st_size > 1000
