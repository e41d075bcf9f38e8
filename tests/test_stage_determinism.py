"""The same code and seeds give the same stage outputs byte for byte: figures without a creation date, executed
notebooks without papermill's and nbclient's times (so dvc.lock's hashes stay the same run to run)."""

import hashlib
import json
from pathlib import Path

import matplotlib.pyplot as plt

from atomlib import stage
from atomlib.figures.style import save_figure


def _digests(paths):
    return [hashlib.md5(Path(p).read_bytes()).hexdigest() for p in paths]


def _figure():
    fig, ax = plt.subplots(figsize=(2, 1.5))
    ax.plot([0, 1, 2], [0, 1, 4], label="x²")
    ax.set_title("a figure")
    return fig


def test_a_figure_saved_twice_is_the_same_file(tmp_path, monkeypatch):
    # matplotlib dates a PDF by SOURCE_DATE_EPOCH where it is set, else by the clock: two different dates
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1000000000")
    first = save_figure(_figure(), str(tmp_path / "one"))
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "2000000000")
    second = save_figure(_figure(), str(tmp_path / "two"))
    assert _digests(first) == _digests(second)
    assert b"CreationDate" not in Path(first[1]).read_bytes()


def _executed(start: str, end: str, injected_id: str) -> dict:
    times = {"start_time": start, "end_time": end, "duration": 1.5}
    return {"metadata": {"papermill": {"input_path": "notebooks/01_x.ipynb", "parameters": {"seed": 0}, **times},
                         "kernelspec": {"name": "atomlib"}},
            "cells": [{"cell_type": "markdown", "metadata": {"papermill": dict(times)}, "source": "# x"},
                      {"cell_type": "code", "source": "1 + 1", "execution_count": 1,
                       "metadata": {"tags": ["parameters"],
                                    "execution": {"iopub.status.busy": start, "shell.execute_reply": end},
                                    "papermill": {"status": "completed", "exception": False, **times}},
                       "outputs": [{"output_type": "execute_result", "data": {"text/plain": "2"}}], "id": "code-1"},
                      # papermill's cell, with the random id it draws
                      {"cell_type": "code", "source": "seed = 0", "id": injected_id, "outputs": [],
                       "metadata": {"tags": ["injected-parameters"]}}]}


def test_run_times_are_taken_out_of_an_executed_notebook():
    a = stage.strip_run_metadata(_executed("2026-01-01T10:00:00", "2026-01-01T10:00:01", "1f0c2a9e"))
    b = stage.strip_run_metadata(_executed("2026-06-30T23:59:58", "2026-07-01T00:00:02", "77b3d0c4"))
    assert json.dumps(a) == json.dumps(b)
    assert a["cells"][2]["id"] == stage.INJECTED_CELL_ID and a["cells"][1]["id"] == "code-1"
    assert "2026" not in json.dumps(a)
    code = a["cells"][1]
    # what the cell did, its tags and the run's parameters stay
    assert code["metadata"] == {"tags": ["parameters"], "papermill": {"status": "completed", "exception": False}}
    assert code["outputs"] == [{"output_type": "execute_result", "data": {"text/plain": "2"}}]
    assert a["metadata"]["papermill"] == {"input_path": "notebooks/01_x.ipynb", "parameters": {"seed": 0}}
    assert a["metadata"]["kernelspec"] == {"name": "atomlib"}


def test_every_cell_of_a_pipeline_notebook_has_an_id():
    # nbformat gives a cell without an id a random one when the notebook is run, a new one every run
    for path in sorted(Path(__file__).resolve().parents[1].glob("notebooks/[0-9][0-9]_*.ipynb")):
        cells = json.loads(path.read_text())["cells"]
        assert all(c.get("id") for c in cells), f"{path.name}: a cell without an id"
