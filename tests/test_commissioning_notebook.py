"""The commissioning notebook end to end under papermill: against both emulators (every check passes, the record
arms) and against a mis-configured one (the check prints FAIL, the record does not pass)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "commissioning.ipynb"


def _kernel() -> str:
    from jupyter_client.kernelspec import KernelSpecManager

    return "atomlib" if "atomlib" in KernelSpecManager().find_kernel_specs() else "python3"


def _run(tmp_path: Path, monkeypatch, **params) -> tuple[list[str], dict]:
    pm = pytest.importorskip("papermill")
    # The kernel must import this checkout's atomlib, whichever one its interpreter has installed.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    shutil.copy(NOTEBOOK, tmp_path / NOTEBOOK.name)
    out = tmp_path / "out.ipynb"
    pm.execute_notebook(str(tmp_path / NOTEBOOK.name), str(out), parameters=params, kernel_name=_kernel(),
                        progress_bar=False, cwd=str(tmp_path))
    text = "".join("".join(o.get("text", "")) for c in json.loads(out.read_text())["cells"]
                   for o in c.get("outputs", []))
    return text.splitlines(), json.loads((tmp_path / "commissioning.json").read_text())


def _status(lines: list[str]) -> dict[str, str]:
    """check name → PASS/FAIL/SKIP from the lines the check cells printed."""
    out = {}
    for line in lines:
        status, _, rest = line.partition(" ")
        if status in ("PASS", "FAIL", "SKIP") and ":" in rest:
            out[rest.split(":", 1)[0]] = status
    return out


def test_the_notebook_is_thin_and_safe_by_default():
    nb = json.loads(NOTEBOOK.read_text())
    code = [("".join(c["source"]), c["metadata"].get("tags", [])) for c in nb["cells"] if c["cell_type"] == "code"]
    assert code[0][1] == ["parameters"]
    assert 'backend = "createc-emulator"' in code[0][0] and "dry_run = True" in code[0][0]
    assert not any(src.lstrip().startswith(("def ", "class ")) or "\ndef " in src for src, _ in code)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("backend", "skipped"), [("createc-emulator", "setpoint_sign"), ("nanonis-emulator", "tip_form_sign")]
)
def test_the_notebook_passes_on_each_emulator_and_the_record_arms(tmp_path, monkeypatch, backend, skipped):
    lines, rec = _run(tmp_path, monkeypatch, backend=backend)
    status = _status(lines)
    assert status == {"z_channel": "PASS", "row_order": "PASS", "backward_scan": "PASS", "pixel_origin": "PASS",
                      "tip_form_sign": "PASS", "setpoint_sign": "PASS", skipped: "SKIP"}
    assert any(line.startswith("PASSED: every check; record written to commissioning.json") for line in lines)
    assert any(line.startswith("VERIFIED by the driver") for line in lines)
    assert rec["passed"] is True and rec["backend"] == backend and rec["dry_run"] is False


@pytest.mark.slow
def test_the_notebook_catches_rows_stored_bottom_up_and_writes_no_passing_record(tmp_path, monkeypatch):
    lines, rec = _run(tmp_path, monkeypatch, backend="createc-emulator",
                      emulator_options={"convention": {"rows": "last-line-first"}})
    status = _status(lines)
    assert status["z_channel"] == "PASS" and status["row_order"] == "FAIL"
    assert any("rows the other way up (y)" in line for line in lines if line.startswith("FAIL row_order"))
    assert any(line.startswith("FAILED: row_order") and "it arms nothing" in line for line in lines)
    assert any(line.startswith("REFUSED by the driver") and "the commissioning failed" in line for line in lines)
    assert rec["passed"] is False


@pytest.mark.slow
def test_the_notebook_rehearses_a_hardware_backend_in_a_dry_run(tmp_path, monkeypatch):
    lines, rec = _run(tmp_path, monkeypatch, backend="nanonis")
    assert lines[0].startswith("DRY-RUN ")
    assert rec["dry_run"] is True and rec["passed"] is True
    assert any(line.startswith("REFUSED by the driver") and "made in a dry run" in line for line in lines)
