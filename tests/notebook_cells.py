"""Run a pipeline notebook's code cells in-process, as papermill would (parameters cell, then the injected
parameters, then the rest), without starting a kernel: for tests of one section of a notebook on data they write."""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def notebook_code(name, from_heading=None):
    """The code of ``notebooks/<name>.ipynb``: (parameters cell, the other code cells). With ``from_heading``, the
    cells before the markdown cell starting with it are left out, except the first code cell after the
    parameters (the imports)."""
    cells = json.loads((ROOT / "notebooks" / f"{name}.ipynb").read_text())["cells"]
    src = lambda c: "".join(c["source"])
    params = next(i for i, c in enumerate(cells) if "parameters" in c["metadata"].get("tags", []))
    code = [i for i, c in enumerate(cells) if c["cell_type"] == "code" and i != params]
    if from_heading is not None:
        start = next(i for i, c in enumerate(cells) if c["cell_type"] == "markdown" and src(c).startswith(from_heading))
        code = [code[0]] + [i for i in code if i >= start]
    return src(cells[params]), [src(cells[i]) for i in code]


def run_notebook_code(name, parameters, from_heading=None):
    """Execute the notebook's code in the current folder with ``parameters`` overriding the parameters cell;
    returns the namespace."""
    params, cells = notebook_code(name, from_heading)
    ns = {}
    exec(compile(params, f"{name} parameters", "exec"), ns)  # noqa: S102 - the project's own notebook
    ns.update(parameters)
    for i, src in enumerate(cells):
        exec(compile(src, f"{name} code cell {i}", "exec"), ns)  # noqa: S102
    return ns
