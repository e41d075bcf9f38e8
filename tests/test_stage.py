"""The stage runner and the derived stage dependencies (atomlib.stage)."""

import json
import textwrap
from pathlib import Path

import pytest

from atomlib import stage

ROOT = Path(__file__).resolve().parents[1]


def test_dvc_yaml_deps_cover_everything_each_notebook_can_run():
    """Every atomlib file a stage's notebook can import (transitively, function-level imports included) is a
    dependency of that stage in dvc.yaml, and nothing else of atomlib is; `python -m atomlib.stage --write`
    regenerates them."""
    assert stage.check(ROOT) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))
    return tmp_path


def _notebook(path: Path, *cells: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    nb = {"cells": [{"cell_type": "code", "source": c, "metadata": {}, "outputs": []} for c in cells]
          + [{"cell_type": "markdown", "source": "import atomlib.never", "metadata": {}}],
          "metadata": {}, "nbformat": 4, "nbformat_minor": 5}
    path.write_text(json.dumps(nb))


def test_closure_follows_function_level_relative_and_entry_point_imports(tmp_path):
    root = _tree(tmp_path, {
        "atomlib/__init__.py": 'ENTRY = "atomlib.env:Env"\n',
        "atomlib/env.py": "",
        "atomlib/a.py": "def f():\n    from atomlib.sub import b\n    return b\n",
        "atomlib/sub/__init__.py": "",
        "atomlib/sub/b.py": "from . import c\nfrom .d import NAME\n",
        "atomlib/sub/c.py": "",
        "atomlib/sub/d.py": "NAME = 1\n",
        "atomlib/unused.py": "",
    })
    got = {p.as_posix() for p in stage.atomlib_closure(["atomlib.a"], root)}
    assert got == {"atomlib/__init__.py", "atomlib/env.py", "atomlib/a.py", "atomlib/sub/__init__.py",
                   "atomlib/sub/b.py", "atomlib/sub/c.py", "atomlib/sub/d.py"}
    # a subpackage whose every file is reached collapses into its folder; a module imported by name is a file
    assert stage._collapse(stage.atomlib_closure(["atomlib.a"], root), root) == [
        "atomlib/__init__.py", "atomlib/a.py", "atomlib/env.py", "atomlib/sub"]


def test_notebook_imports_skip_magics_and_markdown(tmp_path):
    nb = tmp_path / "n.ipynb"
    _notebook(nb, "%matplotlib inline\nimport numpy as np\nfrom atomlib.x import y", ["!ls\n", "import atomlib.z\n"])
    assert stage.notebook_imports(nb) == {"atomlib.x", "atomlib.x.y", "atomlib.z"}


def test_check_names_a_missing_dependency(tmp_path):
    root = _tree(tmp_path, {
        "atomlib/__init__.py": "",
        "atomlib/stage.py": "",
        "atomlib/a.py": "def f():\n    import atomlib.b\n",
        "atomlib/b.py": "",
        "dvc.yaml": """\
            stages:
              one:
                cmd: python -m atomlib.stage one
                deps:
                - notebooks/01_one.ipynb
                - atomlib/__init__.py
                - atomlib/a.py
                - atomlib/stage.py
            """,
    })
    _notebook(root / "notebooks/01_one.ipynb", "from atomlib.a import f")
    assert stage.check(root) == ["one: deps miss atomlib/b.py"]
    stage.write(root)
    assert stage.check(root) == []
    assert "    - atomlib/b.py\n" in (root / "dvc.yaml").read_text()


def test_stage_parameters_are_base_keys_then_the_section():
    params = {"base": {"seed": 3, "budget": "ci", "ci_scale": 0.1}, "train": {"episodes": 5}}
    assert stage.stage_parameters(params, "train") == {"seed": 3, "budget": "ci", "ci_scale": 0.1, "episodes": 5}
    with pytest.raises(stage.StageError, match="no section 'nope'"):
        stage.stage_parameters(params, "nope")


def test_unknown_stage_is_named(tmp_path, capsys, monkeypatch):
    with pytest.raises(stage.StageError, match="notebooks/NN_nope.ipynb"):
        stage.notebook_path("nope", ROOT)
    monkeypatch.chdir(ROOT)
    assert stage.main(["nope"]) == 2
    assert "error:" in capsys.readouterr().err


def test_progress_bars_are_taken_out_of_a_report():
    bar = "".join(f"\rtrain: {k:3d}%|{'█' * (k // 10):<10}| {k}/100 [00:0{k // 50}<00:01, 99.0it/s]" for k in (0, 50, 100))
    nb = {"cells": [
        {"cell_type": "markdown", "source": "text"},
        {"cell_type": "code", "source": "", "outputs": [
            {"output_type": "stream", "name": "stderr", "text": bar},
            {"output_type": "stream", "name": "stderr", "text": "runs: 3it [00:02,  1.2it/s]\n"},
            {"output_type": "stream", "name": "stdout", "text": "budget=full: 2400 episodes\n"},
            {"output_type": "display_data", "data": {"application/vnd.jupyter.widget-view+json": {},
                                                     "text/plain": "evaluate:  10%|█ | 10/100 [00:01<00:09]"}},
            {"output_type": "execute_result", "data": {"text/plain": "{'n': 100}"}}]}]}
    out = stage.strip_progress_bars({**nb, "metadata": {"widgets": {"state": {}}, "papermill": {}}})
    assert out["metadata"] == {"papermill": {}}  # the state of the bars removed with their views
    assert out["cells"][0] == nb["cells"][0]
    kept = out["cells"][1]["outputs"]
    assert [o.get("text", o.get("data", {}).get("text/plain")) for o in kept] == ["budget=full: 2400 episodes\n",
                                                                                  "{'n': 100}"]


def test_two_stages_may_share_a_number_when_their_names_differ():
    """notebooks/03_train.ipynb and notebooks/03_pretrain.ipynb: each name finds its own notebook."""
    assert stage.notebook_path("train", ROOT).name == "03_train.ipynb"
    assert stage.notebook_path("pretrain", ROOT).name == "03_pretrain.ipynb"
