"""Output folders are emptied only when atomlib wrote them; usage errors exit 2 with one error line; params.yaml
is read strictly; no parameter reaches a shell; checkpoints and run files are regular files of bounded size."""

import json
import math
import os
import time

import pytest

from atomlib import params
from atomlib.agent import CheckpointError
from atomlib.agent.checkpoint import load_checkpoint
from atomlib.cli import main
from atomlib.data.store import strict_json
from atomlib.pipeline.outputs import MARKER, OutputFolderError, fresh_dir

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


# -- output folders -----------------------------------------------------------------------------------------
def test_a_folder_with_foreign_files_is_refused_and_kept(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "thesis.tex").write_text("years of work")
    (tmp_path / "out" / "sub").mkdir()
    with pytest.raises(OutputFolderError, match="holds files atomlib did not write"):
        fresh_dir(tmp_path / "out")
    assert (tmp_path / "out" / "thesis.tex").read_text() == "years of work"


def test_marked_empty_and_own_output_folders_are_reused(tmp_path):
    out = fresh_dir(tmp_path / "out")
    assert (out / MARKER).is_file()
    (out / "anything.bin").write_bytes(b"x")  # inside a marked folder: an earlier run's
    assert sorted(os.listdir(fresh_dir(out))) == [MARKER]
    # written before the marker existed: only the stage's own names
    old = tmp_path / "old"
    (old / "episodes" / "rows").mkdir(parents=True)
    (old / "episodes" / "rows" / "ep-00000001.parquet").write_bytes(b"")
    (old / "traces.npz").write_bytes(b"")
    (old / "ingest.json").write_text("{}")
    assert sorted(os.listdir(fresh_dir(old))) == [MARKER]


@pytest.mark.parametrize("where", [".", "~", "/", "project", "parent"])
def test_dangerous_folders_are_refused(tmp_path, monkeypatch, where):
    proj = tmp_path / "proj"
    (proj / "work").mkdir(parents=True)
    (proj / "pyproject.toml").write_text("")
    (proj / "work" / "keep.txt").write_text("k")
    (proj / "home").mkdir()
    (proj / "home" / "keep.txt").write_text("k")
    monkeypatch.chdir(proj / "work")
    monkeypatch.setenv("HOME", str(proj / "home"))
    target = {"project": str(proj), "parent": ".."}.get(where, where)
    with pytest.raises(OutputFolderError):
        fresh_dir(target)
    assert (proj / "work" / "keep.txt").exists() and (proj / "pyproject.toml").exists()
    assert (proj / "home" / "keep.txt").exists()


def test_ingest_out_dot_exits_2_and_deletes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("n")
    assert main(["ingest", "--out", ".", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: output folder '.'")
    assert (tmp_path / "notes.txt").exists()


# -- usage errors -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, words", [
    (["evaluate", "--policy", "baseline", "--seed", "-1"], "--seed"),
    (["evaluate", "--policy", "baseline", "--port", "99999"], "--port"),
    (["evaluate", "--policy", "nonsense"], "--policy"),
    (["build", "--n-atoms", "0"], "--n-atoms"),
    (["train", "--episodes", "1", "--out", "x", "--hidden-sizes", "200000,200000"], "--hidden-sizes"),
])
def test_usage_errors_exit_2_naming_the_option(argv, words, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(err) == 1 and words in err[0]


def test_build_resume_without_out_names_the_option(capsys):
    assert main(["build", "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --resume needs --out: the folder of the build to continue"]


def test_json_output_is_strict():
    out = strict_json({"moved_fraction": math.nan, "x": [1.0, math.inf], "ok": 2})
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text)["moved_fraction"] is None
    assert out["non_finite"] == {"moved_fraction": "nan (not a finite number)", "x[1]": "inf (not a finite number)"}


# -- params.yaml --------------------------------------------------------------------------------------------
def _params_text():
    with open(os.path.join(ROOT, "params.yaml"), encoding="utf-8") as f:
        return f.read()


@pytest.mark.parametrize("content, words", [
    (b"\xff\xfe not utf-8", "not UTF-8"),
    (None, "is a folder"),
    ("base:\n  seed: 1\n  seed: 2\n", "duplicate key 'seed' \\(line 3\\)"),
    ("a: &a [1,1,1,1,1,1,1,1,1]\n" + "".join(f"{c}: &{c} [{','.join(['*' + p] * 15)}]\n"
                                              for p, c in zip("abcdefgh", "bcdefghi")) + "baseline:\n  seeds: *i\n",
     "more than 100 YAML aliases"),
    ("[" * 100_000, "nests too deeply|not valid YAML"),
    ("base: !!python/object/apply:os.system ['touch pwned']\n", "not valid YAML"),
])
def test_malformed_params_files_are_refused_naming_the_problem(tmp_path, content, words):
    p = tmp_path / "params.yaml"
    if content is None:
        p.mkdir()
    elif isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content)
    t0 = time.perf_counter()
    with pytest.raises(params.ParamsError, match=words):
        params.load(p)
    assert time.perf_counter() - t0 < 5


def test_control_characters_in_path_values_are_refused(tmp_path):
    p = tmp_path / "params.yaml"
    p.write_text(_params_text().replace("published_path: data/raw", 'published_path: "data/raw\\nrm -rf ~"'))
    with pytest.raises(params.ParamsError, match="ingest.published_path holds control characters"):
        params.load(p)


def test_params_fifo_is_refused_without_hanging(tmp_path):
    os.mkfifo(tmp_path / "params.yaml")
    with pytest.raises(params.ParamsError, match="not a regular file"):
        params.load(tmp_path / "params.yaml")


def test_a_shell_syntax_parameter_reaches_the_notebook_as_text_and_runs_nothing(tmp_path, monkeypatch, marker):
    import papermill

    from atomlib import stage

    value = f"$(touch {marker})`touch {marker}`;touch {marker} data/raw"
    (tmp_path / "notebooks").mkdir()
    for name in os.listdir(os.path.join(ROOT, "notebooks")):
        if name.endswith(".ipynb"):
            with open(os.path.join(ROOT, "notebooks", name), "rb") as f:
                (tmp_path / "notebooks" / name).write_bytes(f.read())
    text = _params_text()
    assert "published_path: data/raw" in text
    (tmp_path / "params.yaml").write_text(text.replace("published_path: data/raw", f"published_path: {json.dumps(value)}"))
    seen = {}

    def fake_execute(nb, report, parameters, **kw):
        seen.update(parameters)
        from atomlib.pipeline.ingest import published_folder

        published_folder(parameters["published_path"])  # what the notebook does with it

    monkeypatch.setattr(papermill, "execute_notebook", fake_execute)
    monkeypatch.chdir(tmp_path)
    assert stage.main(["ingest"]) == 0
    assert seen["published_path"] == value


# -- checkpoints and run files ------------------------------------------------------------------------------
def test_checkpoint_fifo_and_device_are_refused_without_hanging(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    os.mkfifo(run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="not a regular file"):
        load_checkpoint(run)
    os.unlink(run / "checkpoint.pt")
    os.symlink("/dev/zero", run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="not a regular file"):
        load_checkpoint(run)


def test_checkpoint_size_cap_is_stated(tmp_path, monkeypatch):
    from atomlib.agent import checkpoint

    monkeypatch.setattr(checkpoint, "CHECKPOINT_MAX_BYTES", 10)
    (tmp_path / "checkpoint.pt").write_bytes(b"x" * 11)
    with pytest.raises(CheckpointError, match="11 bytes, more than the 10-byte limit"):
        load_checkpoint(tmp_path / "checkpoint.pt")


def test_evaluate_with_a_fifo_checkpoint_exits_2(tmp_path, capsys):
    os.mkfifo(tmp_path / "checkpoint.pt")
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--policy", str(tmp_path / "checkpoint.pt")])
    assert exc.value.code == 2
    run = tmp_path / "run"
    run.mkdir()
    os.mkfifo(run / "checkpoint.pt")
    assert main(["evaluate", "--policy", str(run), "--episodes", "1", "--quiet"]) == 2
    assert "not a regular file" in capsys.readouterr().err


def test_stale_checkpoint_temporaries_are_removed_on_resume(tmp_path):
    from atomlib.agent import SACConfig, Trainer
    from atomlib.agent.toy import PointReachEnv

    d = tmp_path / "run"
    Trainer(PointReachEnv(), SACConfig(hidden_sizes=(8,)), seed=0, out_dir=d, checkpoint_every=2,
            durable=False).run(2, progress=False)
    (d / ".checkpoint.pt.tmp-123-456").write_bytes(b"partial")
    Trainer(PointReachEnv(), SACConfig(hidden_sizes=(8,)), seed=0, out_dir=d, resume=True, checkpoint_every=2,
            durable=False)
    assert not list(d.glob(".checkpoint.pt.tmp-*"))
