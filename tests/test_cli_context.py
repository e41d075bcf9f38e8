"""python -m atomlib classifier-train --model context and evaluate --scan-policy context."""

import json

import pytest

from atomlib.classifier import MovementClassifier
from atomlib.classifier_context import ContextClassifier
from atomlib.cli import main


@pytest.fixture(scope="module")
def context_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("ctx") / "ctx.pt"
    args = ["classifier-train", "--model", "context", "--n-traces", "80", "--epochs", "2", "--prior-tips", "1",
            "--out", str(path), "--quiet"]
    assert main(args) == 0
    return path


def test_classifier_train_context_prints_held_out_metrics_and_saves(context_file, capsys, tmp_path):
    out = tmp_path / "again.pt"
    assert main(["classifier-train", "--model", "context", "--n-traces", "80", "--epochs", "2", "--prior-tips", "1",
                 "--out", str(out), "--quiet"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert a["model"] == "context" and a["n_test"] == 8 and a["n_train"] == 72
    assert a["tips"] == ["tip1", "tip2", "tip3", "prior0"]
    assert {"balanced_accuracy", "tpr", "tnr", "accuracy"} <= set(a)
    assert repr(ContextClassifier.load(out)).startswith("ContextClassifier(members=3")


@pytest.fixture(scope="module")
def follow_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("follow") / "follow.pt"
    assert main(["classifier-train", "--model", "follow", "--n-traces", "80", "--epochs", "2", "--out", str(path),
                 "--quiet"]) == 0
    return path


def test_evaluate_with_the_follow_landing(context_file, follow_file, capsys):
    capsys.readouterr()
    assert main(["evaluate", "--policy", "baseline", "--episodes", "3", "--fast", "--quiet", "--scan-policy", "context",
                 "--classifier", str(context_file), "--landing", "follow", "--follow-classifier", str(follow_file),
                 "--follow-threshold", "0.8"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["classifier"] == {"loaded": str(context_file), "landing": "follow", "follow_loaded": str(follow_file),
                                 "follow_threshold": 0.8}
    assert 0 < res["scans_per_manipulation"] <= 1 and res["scan_counts"]["decisions"] > 0


def test_classifier_train_follow_labels_by_following(follow_file, capsys):
    assert main(["classifier-train", "--model", "follow", "--n-traces", "80", "--epochs", "1", "--out",
                 str(follow_file.parent / "again.pt"), "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["model"] == "follow"


def test_evaluate_with_the_context_scan_policy(context_file, capsys):
    assert main(["evaluate", "--policy", "baseline", "--episodes", "3", "--fast", "--quiet", "--scan-policy", "context",
                 "--classifier", str(context_file)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["scan_policy"] == "context" and res["classifier"] == {"loaded": str(context_file)}
    assert 0 < res["scans_per_manipulation"] <= 1 and res["scan_counts"]["decisions"] > 0


@pytest.mark.parametrize("extra, message", [
    (["evaluate", "--policy", "baseline", "--scan-policy", "context"], "--scan-policy context needs --classifier"),
    (["evaluate", "--policy", "baseline", "--scan-policy", "context", "--classifier", "PAPER"], "paper's CNN"),
    (["evaluate", "--policy", "baseline", "--scan-policy", "always", "--classifier", "PAPER"], "only used with"),
    (["classifier-train", "--model", "context", "--traces", "x.npz", "--out", "OUT"], "leave --traces out"),
    (["classifier-train", "--model", "paper", "--out", "OUT"], "needs --traces"),
    (["classifier-train", "--model", "context", "--tips", "tip9", "--out", "OUT"], "--tips 'tip9'"),
    (["classifier-train", "--model", "context", "--n-traces", "2", "--out", "OUT"], "--test-fraction"),
    (["classifier-train", "--model", "follow", "--traces", "x.npz", "--out", "OUT"], "--model follow trains on"),
    (["evaluate", "--policy", "baseline", "--scan-policy", "paper", "--landing", "end"], "only used with --scan-policy context"),
    (["evaluate", "--policy", "baseline", "--scan-policy", "context", "--classifier", "PAPER", "--landing", "follow"],
     "--landing follow needs --follow-classifier"),
    (["evaluate", "--policy", "baseline", "--scan-policy", "context", "--classifier", "PAPER", "--follow-classifier",
      "PAPER"], "only used with --landing follow"),
    (["evaluate", "--policy", "baseline", "--scan-policy", "context", "--classifier", "PAPER", "--landing", "follow",
      "--follow-classifier", "OUT"], "--follow-classifier"),
])
def test_usage_errors_name_the_value(extra, message, tmp_path, capsys):
    paper = MovementClassifier().save(tmp_path / "paper.pt")
    args = [str(paper) if a == "PAPER" else str(tmp_path / "o.pt") if a == "OUT" else a for a in extra]
    assert main(args) == 2
    assert message in capsys.readouterr().err
