"""Run one pipeline stage, and derive which atomlib files a stage can run.

``python -m atomlib.stage NAME`` is the whole ``cmd`` of every stage in dvc.yaml: it validates params.yaml (a
typo fails before any stage works, naming the key), creates the output folders, and executes
``notebooks/NN_NAME.ipynb`` under papermill with the kernel ``make`` registers, into ``reports/NN_NAME.ipynb``.
The notebook's parameters are ``base.seed``, ``base.budget``, ``base.ci_scale`` and the keys of the params
section named like the stage, passed as typed values through papermill's Python API: nothing is pasted into a
shell line, so a parameter value is never run as a command and a path with spaces stays one value.

``python -m atomlib.stage --deps`` prints, for each stage, the atomlib files its notebook can run: the
transitive closure of its imports, function-level imports and ``"atomlib.x:name"`` entry-point strings included,
plus the runner itself. ``--check`` compares them with dvc.yaml's ``deps`` and exits 1 naming what is missing
or extra; ``--write`` rewrites those entries of dvc.yaml. A stage's ``deps`` are derived, never hand-written,
so a code change cannot leave a figure that ``dvc repro`` calls up to date.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import sys
from collections.abc import Iterable
from pathlib import Path

from atomlib import params as params_mod
from atomlib.data.store import atomic_write_bytes

__all__ = ["OUTPUT_DIRS", "StageError", "atomlib_closure", "notebook_imports", "run_stage", "stage_deps",
           "strip_progress_bars", "strip_run_metadata"]

OUTPUT_DIRS = ("reports", "figures", "metrics", "plots", "data", "timings")
"""Folders the stages write into (a clean clone has none)."""

KERNEL = "atomlib"
"""The Jupyter kernel ``make`` registers inside the project's virtual environment."""

BASE_PARAMETERS = ("seed", "budget", "ci_scale")
"""Keys of params.yaml's ``base`` section that every notebook receives."""

_RUNNER = "atomlib.stage"
_ENTRY_POINT = re.compile(r"^(atomlib(?:\.[A-Za-z_]\w*)*)(?::[A-Za-z_][\w.]*)?$")


class StageError(ValueError):
    """A stage name, notebook or dvc.yaml entry is not what the pipeline expects; the message names it."""


def notebook_path(name: str, root: Path = Path(".")) -> Path:
    """The notebook of stage ``name``: ``notebooks/NN_<name>.ipynb`` (exactly one must exist)."""
    found = sorted((root / "notebooks").glob(f"[0-9][0-9]_{name}.ipynb"))
    if len(found) != 1:
        known = sorted(p.stem.split("_", 1)[1] for p in (root / "notebooks").glob("[0-9][0-9]_*.ipynb"))
        raise StageError(f"stage {name!r}: expected one notebooks/NN_{name}.ipynb, found {len(found)}; "
                         f"stages with a notebook: {known}")
    return found[0]


def stage_parameters(params: dict, name: str) -> dict:
    """The notebook parameters of stage ``name``: the shared ``base`` keys, then the stage's own section."""
    if name not in params:
        raise StageError(f"params.yaml has no section {name!r} for stage {name!r}; sections: {sorted(params)}")
    base = params.get("base", {})
    return {**{k: base[k] for k in BASE_PARAMETERS}, **params[name]}


def run_stage(name: str, params_file: str | Path = "params.yaml", root: Path = Path("."),
              progress_bar: bool = True, kernel_name: str = KERNEL) -> Path:
    """Validate params.yaml, then execute stage ``name``'s notebook into ``reports/``; returns the report path."""
    import papermill

    params = params_mod.load(root / params_file)
    nb = notebook_path(name, root)
    for d in OUTPUT_DIRS:
        (root / d).mkdir(parents=True, exist_ok=True)
    report = root / "reports" / nb.name
    # The rows of the run folders a stage writes carry this as their time (atomlib.data.schema.wall_clock_s, the
    # reproducible-builds convention): a stage's wall-clock is not one of its results, and with it fixed the same
    # code and seeds write the same files, so dvc.lock's hashes of them stay put from run to run and machine to
    # machine. Its kernel inherits this process's environment.
    os.environ.setdefault("SOURCE_DATE_EPOCH", "0")
    try:
        # the kernel's stderr (where the progress bars of training, evaluation and builds go) is echoed live to
        # this process's stderr, the terminal of `make repro`; the bars are then taken out of the report
        # record_timing=False: nbclient writes no per-cell execution timestamps (the report of the same code and
        # seeds is then the same file run to run, and so is its hash in dvc.lock)
        papermill.execute_notebook(str(nb), str(report), parameters=stage_parameters(params, name),
                                   kernel_name=kernel_name, progress_bar=progress_bar, stderr_file=sys.stderr,
                                   extra_arguments=[f"--IPKernelApp.exec_lines={_TEXT_BARS}"], record_timing=False)
    finally:
        if report.exists():
            text = report.read_text(encoding="utf-8")
            clean = strip_run_metadata(strip_progress_bars(json.loads(text)))
            out = json.dumps(clean, indent=1, ensure_ascii=False) + "\n"
            if out != text:
                atomic_write_bytes(report, out.encode("utf-8"))
    return report


_TEXT_BARS = "import tqdm.auto, tqdm.std; tqdm.auto.tqdm = tqdm.std.tqdm"
"""Run in the stage's kernel before the notebook: ``tqdm.auto`` bars are text bars on stderr (which reaches the
terminal), not widgets (which would not, and whose state would fill the report's metadata)."""

_PROGRESS_BAR = re.compile(r"^[^\n]*(\d+%\|[^\n]*\|\s*\S+/\S+|: *\d+\S* \[\d+:\d+)[^\n]*$")
"""A tqdm line: ``desc:  42%|████      | 42/100 [00:01<00:02, 30.1it/s]`` (or ``desc: 12it [00:01, …]``)."""


def _without_bars(text: str) -> str:
    """``text`` without its progress-bar lines (a bar redraws itself after a carriage return)."""
    keep = []
    for line in text.split("\n"):
        pieces = [p for p in line.split("\r") if p.strip()]
        rest = [p for p in pieces if not _PROGRESS_BAR.match(p)]
        if rest or not pieces:
            keep.append(rest[-1] if rest else line)
    return "\n".join(keep)


def strip_progress_bars(nb: dict) -> dict:
    """A notebook (as JSON) without progress-bar output: tqdm's text bars in stream outputs, and its widget
    bars (a widget view whose text form is a bar); other output is kept as it was."""
    cells = []
    for cell in nb.get("cells", []):
        if cell.get("cell_type") != "code":
            cells.append(cell)
            continue
        outputs = []
        for o in cell.get("outputs", []):
            if o.get("output_type") == "stream":
                text = _without_bars("".join(o.get("text", "")))
                if text.strip():
                    outputs.append({**o, "text": text})
                continue
            data = o.get("data", {})
            plain = "".join(data.get("text/plain", ""))
            if "application/vnd.jupyter.widget-view+json" in data and _PROGRESS_BAR.match(plain.strip()):
                continue
            outputs.append(o)
        cells.append({**cell, "outputs": outputs})
    meta = dict(nb.get("metadata", {}))
    if not any("application/vnd.jupyter.widget-view+json" in o.get("data", {}) for c in cells
               for o in c.get("outputs", [])):
        meta.pop("widgets", None)  # the state of the widgets taken out with their views
    return {**nb, "cells": cells, **({"metadata": meta} if "metadata" in nb else {})}


_PAPERMILL_TIMES = ("start_time", "end_time", "duration")
"""Keys of papermill's metadata (the notebook's and each cell's) that hold when the run happened."""


INJECTED_CELL_ID = "injected-parameters"
"""The id of papermill's cell of the injected parameters in an executed notebook (papermill draws a random one)."""


def strip_run_metadata(nb: dict) -> dict:
    """A notebook (as JSON) without what says when it ran: papermill's start/end times and durations (of the
    notebook and of each cell), nbclient's per-cell ``execution`` timestamps, and the random id papermill gives
    its cell of the injected parameters (:data:`INJECTED_CELL_ID` instead). What a cell printed, its status and
    any exception are kept, so the same code and seeds give the same file run to run."""
    def without_times(meta: dict, cell: bool) -> dict:
        meta = {k: v for k, v in meta.items() if not (cell and k == "execution")}
        if isinstance(meta.get("papermill"), dict):
            meta["papermill"] = {k: v for k, v in meta["papermill"].items() if k not in _PAPERMILL_TIMES}
        return meta

    cells = [{**c, "metadata": without_times(c["metadata"], True)} if isinstance(c.get("metadata"), dict) else c
             for c in nb.get("cells", [])]
    # papermill's cell of the injected parameters gets a random id every run (nbformat's new_code_cell)
    cells = [{**c, "id": INJECTED_CELL_ID} if "injected-parameters" in c.get("metadata", {}).get("tags", []) else c
             for c in cells]
    out = {**nb, "cells": cells}
    if isinstance(nb.get("metadata"), dict):
        out["metadata"] = without_times(nb["metadata"], False)
    return out


# ---------------------------------------------------------------------------------------------- dependencies


def _code_of_notebook(path: Path) -> str:
    """The code cells of a notebook, IPython magics and shell escapes left out."""
    nb = json.loads(path.read_text())
    lines = []
    for cell in nb.get("cells", []):
        if cell.get("cell_type") != "code":
            continue
        src = cell.get("source", "")
        src = "".join(src) if isinstance(src, list) else src
        lines += [ln for ln in src.splitlines() if not ln.lstrip().startswith(("%", "!"))]
    return "\n".join(lines)


def _referenced_modules(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Every module an AST can import: ``import``/``from`` statements anywhere (function bodies included,
    relative ones resolved against ``module``) and string constants of the form ``atomlib.x`` / ``atomlib.x:y``
    (gymnasium entry points, ``importlib.import_module`` arguments)."""
    out: set[str] = set()
    pkg = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import submodule`
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = _ENTRY_POINT.match(node.value)
            if m and "." in m.group(1):
                out.add(m.group(1))
    return {m for m in out if m == "atomlib" or m.startswith("atomlib.")}


def _module_files(module: str, src_root: Path) -> list[Path]:
    """Files that importing ``module`` executes: every enclosing package's ``__init__.py`` and the module
    itself; an empty list when ``module`` is not a module of the tree (e.g. a class imported by name)."""
    parts = module.split(".")
    files = []
    for i in range(1, len(parts) + 1):
        stem = src_root.joinpath(*parts[:i])
        if (stem / "__init__.py").is_file():
            files.append(stem / "__init__.py")
        elif stem.with_suffix(".py").is_file():
            files.append(stem.with_suffix(".py"))
            break  # a module file: the rest of the dotted name is inside it
        else:
            break  # not a module of the tree
    return files


def atomlib_closure(modules: Iterable[str], src_root: Path = Path(".")) -> set[Path]:
    """The atomlib source files (relative to ``src_root``) that importing ``modules`` can run, transitively."""
    seen: set[Path] = set()
    todo = list(modules)
    done: set[str] = set()
    while todo:
        mod = todo.pop()
        if mod in done:
            continue
        done.add(mod)
        for f in _module_files(mod, src_root):
            if f in seen:
                continue
            seen.add(f)
            rel = f.relative_to(src_root)
            is_pkg = f.name == "__init__.py"
            name = ".".join(rel.with_suffix("").parts[:-1] if is_pkg else rel.with_suffix("").parts)
            todo.extend(_referenced_modules(ast.parse(f.read_text(), str(f)), name, is_pkg))
    return {f.relative_to(src_root) for f in seen}


def notebook_imports(path: Path) -> set[str]:
    """The atomlib modules a notebook's code cells import."""
    return _referenced_modules(ast.parse(_code_of_notebook(path), str(path)), "__notebook__", False)


def _collapse(files: set[Path], src_root: Path) -> list[str]:
    """Paths for dvc.yaml: a package folder when every .py file below it is needed, else the files."""
    out: set[Path] = set(files)
    # subpackages only: the top package as a whole would make every new module a dependency of every stage
    packages = sorted({p for f in files for p in f.parents
                       if len(p.parts) > 1 and (src_root / p / "__init__.py").is_file()},
                      key=lambda p: len(p.parts), reverse=True)
    for pkg in packages:
        below = {f.relative_to(src_root) for f in (src_root / pkg).rglob("*.py")}
        if below and below <= files:
            out = {f for f in out if pkg not in f.parents} | {pkg}
    # a folder inside a collected folder is covered by it
    out = {p for p in out if not any(q in p.parents for q in out if q != p)}
    return sorted(p.as_posix() for p in out)


def stage_deps(name: str, root: Path = Path(".")) -> list[str]:
    """dvc.yaml ``deps`` entries for the atomlib code of stage ``name`` (the runner's closure included)."""
    mods = notebook_imports(notebook_path(name, root)) | {_RUNNER}
    return _collapse(atomlib_closure(mods, root), root)


def _dvc_stages(root: Path) -> dict:
    import yaml

    return yaml.safe_load((root / "dvc.yaml").read_text())["stages"]


def check(root: Path = Path(".")) -> list[str]:
    """Differences between dvc.yaml's atomlib deps and the derived ones, one line each (empty: honest)."""
    problems = []
    for name, stage in _dvc_stages(root).items():
        listed = {d for d in stage.get("deps", []) if d.split("/")[0] == "atomlib"}
        want = set(stage_deps(name, root))
        nb = notebook_path(name, root).relative_to(root).as_posix()
        if nb not in stage.get("deps", []):
            problems.append(f"{name}: deps miss its notebook {nb}")
        problems += [f"{name}: deps miss {d}" for d in sorted(want - listed)]
        problems += [f"{name}: deps list {d}, which its notebook cannot run" for d in sorted(listed - want)]
    return problems


def write(root: Path = Path(".")) -> None:
    """Rewrite the atomlib entries of every stage's ``deps`` in dvc.yaml with the derived ones (in place,
    keeping everything else of the file as it is)."""
    path = root / "dvc.yaml"
    lines = path.read_text().splitlines(keepends=True)
    out, stage, in_deps = [], None, False
    for line in lines:
        m = re.match(r"^  ([A-Za-z_][\w-]*):\s*$", line)
        if m:
            stage, in_deps = m.group(1), False
        if re.match(r"^    deps:\s*$", line):
            in_deps = True
            out.append(line)
            continue
        if in_deps:
            if line.startswith("    - "):
                if line[6:].strip().split("/")[0] == "atomlib":
                    continue
                out.append(line)
                continue
            out += [f"    - {d}\n" for d in stage_deps(stage, root)]
            in_deps = False
        out.append(line)
    if in_deps:  # the file ends with a deps list
        out += [f"    - {d}\n" for d in stage_deps(stage, root)]
    atomic_write_bytes(path, "".join(out).encode())


def main(argv: list[str] | None = None) -> int:
    """``python -m atomlib.stage NAME`` runs a stage; ``--deps`` / ``--check`` / ``--write`` see the module doc."""
    ap = argparse.ArgumentParser(prog="python -m atomlib.stage", description=__doc__.split("\n\n")[0])
    ap.add_argument("name", nargs="?", help="stage to run (a section of params.yaml with a notebook)")
    ap.add_argument("--params", default="params.yaml", help="the params file (default params.yaml)")
    ap.add_argument("--deps", action="store_true", help="print each stage's derived atomlib deps as JSON")
    ap.add_argument("--check", action="store_true", help="exit 1 when dvc.yaml's deps differ from the derived")
    ap.add_argument("--write", action="store_true", help="rewrite dvc.yaml's atomlib deps with the derived")
    args = ap.parse_args(argv)
    root = Path(".")
    try:
        if args.deps:
            print(json.dumps({n: stage_deps(n, root) for n in _dvc_stages(root)}, indent=1))
            return 0
        if args.write:
            write(root)
            return 0
        if args.check:
            problems = check(root)
            for p in problems:
                print(p, file=sys.stderr)
            return 1 if problems else 0
        if not args.name:
            ap.error("give a stage NAME, or --deps / --check / --write")
        run_stage(args.name, args.params, root)
    except (StageError, params_mod.ParamsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
