"""params.yaml validation and the notebooks' parameter cells."""

import json
from pathlib import Path

import pytest
import yaml

from atomlib.params import ParamsError, load, scaled, validate

ROOT = Path(__file__).resolve().parents[1]


def test_repository_params_are_valid():
    load(ROOT / "params.yaml")


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda p: p["baseline"].update(episodes="many"), "baseline.episodes must be an integer"),
        (lambda p: p["baseline"].update(epsiodes=3), "unknown key baseline.epsiodes"),
        (lambda p: p["base"].update(budget="huge"), "base.budget='huge' is not one of"),
        (lambda p: p["baseline"].update(seeds=0), r"baseline.seeds=0 is outside \[1, 100\]"),
        (lambda p: p.update(trian={}), "unknown section 'trian'"),
        (lambda p: p["baseline"].pop("tips"), "lacks keys \\['tips'\\]"),
    ],
)
def test_malformed_params_name_the_key(mutate, match):
    p = yaml.safe_load((ROOT / "params.yaml").read_text())
    mutate(p)
    with pytest.raises(ParamsError, match=match):
        validate(p)


def test_invalid_yaml_is_reported(tmp_path):
    f = tmp_path / "params.yaml"
    f.write_text("base: [unclosed\n")
    with pytest.raises(ParamsError, match="not valid YAML"):
        load(f)


def test_budget_scaling():
    assert scaled(2000, "full", 0.05) == 2000
    assert scaled(2000, "ci", 0.05) == 100
    assert scaled(10, "ci", 0.05, minimum=20) == 20
    with pytest.raises(ParamsError):
        scaled(10, "tiny", 0.05)


def test_each_notebook_parameters_cell_matches_its_params_section():
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    for stage in dvc["stages"]:
        nb_path = next((ROOT / "notebooks").glob(f"*_{stage}.ipynb"))
        nb = json.loads(nb_path.read_text())
        cell = next(c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", []))
        names = {line.split("=")[0].strip() for line in "".join(cell["source"]).splitlines() if "=" in line}
        base = {"seed", "budget", "ci_scale"}
        assert names == set(params[stage]) | base, (stage, names)
        assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code"), f"{nb_path} has outputs"


def test_dvc_yaml_is_valid_and_lists_the_design_stages():
    """dvc itself parses dvc.yaml (schema and ${params} interpolation) and finds the pipeline's stages."""
    import shutil
    import subprocess
    import sys

    dvc = shutil.which("dvc", path=str(Path(sys.executable).parent)) or shutil.which("dvc")
    assert dvc is not None, "dvc (in environment.lock) is not installed"
    out = subprocess.run([dvc, "stage", "list", "--names-only"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ingest", "classifier", "train", "pretrain", "baseline", "sites", "kagome",
                                 "supplement", "report"]


@pytest.mark.parametrize("section,key,value,match", [
    ("train", "tip_schedule", "0:tip1,10:tip9", "train.tip_schedule.*unknown tips"),
    ("train", "tip_schedule", "0:tip1,5", "train.tip_schedule.*EPISODE:TIP"),
    ("train", "scan_policy", "sometimes", "train.scan_policy='sometimes' is not one of"),
    ("ingest", "tips", "tip1,tipX", "ingest.tips='tip1,tipX' must list tips"),
    ("kagome", "agent_tip", "tip7", "kagome.agent_tip='tip7' is not one of"),
    ("kagome", "agent", "scratch", "kagome.agent='scratch' is not one of"),
    ("kagome", "scan_min", -0.5, r"kagome.scan_min=-0.5 is outside"),
    ("kagome", "manipulation_min", "fast", "kagome.manipulation_min must be a number, got 'fast'"),
    ("classifier", "test_fraction", 0.95, r"classifier.test_fraction=0.95 is outside"),
    ("pretrain", "episodes", 0, r"pretrain.episodes=0 is outside"),
    ("pretrain", "episodes", "lots", "pretrain.episodes must be an integer, got 'lots'"),
    ("pretrain", "context", 65, r"pretrain.context=65 is outside \[1, 64\]"),
    ("pretrain", "tips", "tip1,prior:3", "pretrain.tips='tip1,prior:3' must list tips"),
    ("pretrain", "unseen_from", -1, r"pretrain.unseen_from=-1 is outside"),
    ("pretrain", "finetune_episodes", 2.5, "pretrain.finetune_episodes must be an integer, got 2.5"),
])
def test_stage_params_are_checked(section, key, value, match):
    p = yaml.safe_load((ROOT / "params.yaml").read_text())
    p[section][key] = value
    with pytest.raises(ParamsError, match=match):
        validate(p)
