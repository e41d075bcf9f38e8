"""Each pipeline notebook runs under papermill with tiny parameters (the kernel `make` registers), in the
pipeline's order (later notebooks read what earlier ones wrote), in a scratch folder."""

import json
import shutil
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
pm = pytest.importorskip("papermill")

# Tiny runs: the CI budget with a scale that leaves every count at its minimum.
TINY_BASE = {"budget": "ci", "ci_scale": 0.001}
TINY = {
    "01_ingest": {"n_traces": 60},
    "02_classifier": {"epochs": 1},
    "03_train": {"episodes": 30, "tip_schedule": "0:tip1,10:tip2,20:tip3"},
    "03_pretrain": {"unseen_tips": 1, "tips": "tip2"},
    "04_baseline": {"tips": "tip2", "seeds": 1, "episodes": 20, "tune_episodes": 20, "rl_episodes": 20},
    "05_sites": {},
    "06_kagome": {"seeds": 1, "agent_tip": "tip2"},
    "07_supplement": {"co_episodes": 20, "alt_episodes": 20},
    "08_report": {},
}
EXPECT = {
    "01_ingest": (["fig1b_sites", "fig1c_scan"], "ingest.json"),
    "02_classifier": (["figS3_current_traces"], "classifier.json"),
    "03_train": (["fig2ab_training", "fig2c_errors", "figS4_site_probability", "figS5_agent_actions",
                  "figS6_bias_conductance", "figS7_tip_changes", "figS8_actions_by_tip"], "train.json"),
    "03_pretrain": (["fig_pretrain_unseen_tips"], "pretrain.json"),
    "04_baseline": (["fig2de_baseline_vs_rl", "fig2f_baseline_tip_path"], "baseline.json"),
    "05_sites": (["fig3a_displacements"], "sites.json"),
    "06_kagome": (["fig3c_kagome", "figS9_units"], "kagome.json"),
    "07_supplement": (["figS1_co_close", "figS2_co_highbias", "figS10_alternative_reward", "fidelity_sim_vs_published"],
                      "supplement.json"),
    "08_report": ([], "report.json"),
}


def _kernel() -> str:
    from jupyter_client.kernelspec import KernelSpecManager

    names = KernelSpecManager().find_kernel_specs()
    return "atomlib" if "atomlib" in names else "python3"


def test_tiny_parameters_cover_every_stage():
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    stems = {p.stem for p in (ROOT / "notebooks").glob("0*_*.ipynb")}
    assert set(TINY) == stems == set(EXPECT)
    assert {s.split("_", 1)[1] for s in stems} == set(dvc["stages"])


@pytest.mark.slow
def test_pipeline_notebooks_run_in_order_with_tiny_parameters(tmp_path, monkeypatch):
    """Each stage through the runner dvc.yaml calls (python -m atomlib.stage NAME), on a params.yaml of tiny
    values, in a scratch project folder."""
    from atomlib.stage import run_stage

    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["base"].update(TINY_BASE)
    for name, tiny in TINY.items():
        params[name.split("_", 1)[1]].update(tiny)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    (tmp_path / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path)
    for name in sorted(TINY):
        shutil.copy(ROOT / "notebooks" / f"{name}.ipynb", tmp_path / "notebooks")
        run_stage(name.split("_", 1)[1], "params.yaml", tmp_path, progress_bar=False, kernel_name=_kernel())
        stems, metrics = EXPECT[name]
        for stem in stems:
            for ext in ("png", "pdf"):
                f = tmp_path / "figures" / f"{stem}.{ext}"
                assert f.exists() and f.stat().st_size > 1000, f"{name} did not write {f.name}"
        json.loads((tmp_path / "metrics" / metrics).read_text())
    # What the reviewer reads: the simulator was the source, and the metrics hold the numbers.
    assert json.loads((tmp_path / "metrics" / "ingest.json").read_text())["source"] == "simulator"
    base = json.loads((tmp_path / "metrics" / "baseline.json").read_text())
    assert set(base["baseline_success"]) == {"tip2"} and set(base["rl_success"]) == {"tip2"}
    train = json.loads((tmp_path / "metrics" / "train.json").read_text())
    assert 0.0 <= train["best100_success"] <= 1.0 and [s["tip"] for s in train["stretches"]] == ["tip1", "tip2", "tip3"]
    assert json.loads((tmp_path / "metrics" / "kagome.json").read_text())["manipulations"] >= 1
    fidelity = json.loads((tmp_path / "metrics" / "fidelity.json").read_text())
    assert fidelity["skipped"] is True and "no published dataset" in fidelity["reason"]
    curve = (tmp_path / "plots" / "train_curve.csv").read_text().splitlines()
    assert curve[0].startswith("episode,") and len(curve) == 31
    # timings and long lists live beside the metrics, not in them (metrics are the same on every run)
    assert "wall_s" not in train and all("wall_s" not in s for s in train["stretches"])
    assert json.loads((tmp_path / "timings" / "train.json").read_text())["wall_s"] > 0
    assert "builds" not in json.loads((tmp_path / "metrics" / "kagome.json").read_text())
    assert base["per_seed"]["baseline_success"]["tip2"] == [base["baseline_success"]["tip2"]]
    # the report: every claim a row, the counts in metrics/report.json, no git repository here to compare with
    md = (tmp_path / "reports" / "reproduction.md").read_text()
    verdicts = json.loads((tmp_path / "metrics" / "report.json").read_text())["verdicts"]
    assert md.count("\n| ") == 2 + verdicts["claims"] + verdicts["beyond_paper"]
    assert "no committed metrics to compare with" in md and (tmp_path / "reports" / "reproduction.html").exists()
