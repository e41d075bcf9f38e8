"""python -m atomlib classifier-train, and evaluate --scan-policy: JSON on stdout, usage errors exit 2."""

import io
import json
import re

import numpy as np
import pytest

from atomlib.classifier import MovementClassifier
from atomlib.cli import main
from atomlib.pipeline.ingest import ingest, load_trace_dataset
from tests.published_writer import write_published


@pytest.fixture(scope="module")
def traces_npz(tmp_path_factory):
    """A traces.npz as the ingest stage writes it (simulator source)."""
    out = tmp_path_factory.mktemp("ingest")
    ingest(out, published_path=None, n_traces=90, seed=0, progress=False)
    return out / "traces.npz"


@pytest.fixture(scope="module")
def classifier_file(traces_npz, tmp_path_factory):
    path = tmp_path_factory.mktemp("clf") / "clf.pt"
    assert main(["classifier-train", "--traces", str(traces_npz), "--out", str(path), "--epochs", "2", "--quiet"]) == 0
    return path


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_classifier_train_prints_held_out_metrics_and_saves_the_model(traces_npz, tmp_path, capsys):
    out = tmp_path / "sub" / "clf.pt"
    args = ["classifier-train", "--traces", str(traces_npz), "--out", str(out), "--seed", "3", "--epochs", "1", "--quiet"]
    assert main(args) == 0
    a = _json(capsys)
    assert {"accuracy", "tpr", "tnr", "n", "n_moved", "n_stayed", "n_train", "n_test"} <= set(a)
    assert a["n"] == a["n_test"] == 9 and a["n_train"] == 81 and a["n_moved"] + a["n_stayed"] == 9
    assert a["source"] == "simulated" and a["epochs"] == 1 and 0.0 <= a["accuracy"] <= 1.0
    # the saved model gives the printed held-out numbers on the same seeded split
    clf = MovementClassifier.load(out)
    _, test = load_trace_dataset(traces_npz).split(0.1, seed=3)
    m = clf.evaluate(test.traces, test.labels)
    assert (m["accuracy"], m["tpr"], m["tnr"]) == (a["accuracy"], a["tpr"], a["tnr"])
    assert main(args) == 0  # same seed, same split and weights
    b = _json(capsys)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_classifier_train_on_the_published_data_trains_on_its_traces(tmp_path, capsys):
    """With the paper's traces in data/raw (published format) the ingest stage labels them and the classifier
    trains on them, not on the simulator's."""
    flags = write_published(tmp_path / "raw", n_episodes=6, n_steps=4, seed=5)
    summary = ingest(tmp_path / "ingest", published_path=str(tmp_path / "raw"), progress=False)
    assert summary["source"] == "published" and summary["n_traces"] == len(flags) == 24
    np.testing.assert_array_equal(load_trace_dataset(tmp_path / "ingest" / "traces.npz").labels, flags)
    assert main(["classifier-train", "--traces", str(tmp_path / "ingest" / "traces.npz"), "--out",
                 str(tmp_path / "clf.pt"), "--epochs", "1", "--quiet"]) == 0
    out = _json(capsys)
    assert out["source"] == "published" and out["n_traces"] == 24 and out["n_test"] == 2
    assert MovementClassifier.load(tmp_path / "clf.pt").n_trained == 22


def _npz(path, traces, labels):
    lengths = np.array([len(t) for t in traces], dtype=np.int64)
    flat = np.concatenate([np.asarray(t, float) for t in traces]) if traces else np.zeros(0)
    buf = io.BytesIO()
    np.savez_compressed(buf, lengths=lengths, flat=flat, labels=np.asarray(labels, bool),
                        meta=np.frombuffer(b"{}", dtype=np.uint8))
    path.write_bytes(buf.getvalue())
    return str(path)


@pytest.mark.parametrize("case, expect", [
    ("nan", r"record 2 has 1 non-finite samples"),
    ("empty", r"record 1 has a zero-length trace"),
    ("labels", r"labels has 3 entries for 4 traces"),
    ("one", r"holds 1 record"),
])
def test_classifier_train_names_the_file_and_record_of_a_bad_traces_file(case, expect, tmp_path, capsys):
    rng = np.random.default_rng(0)
    tr = [rng.normal(1e-8, 1e-10, 100) for _ in range(4)]
    labels = [True, False, True, False]
    if case == "nan":
        tr[2][50] = np.nan
    elif case == "empty":
        tr[1] = np.zeros(0)
    elif case == "labels":
        labels = labels[:3]
    elif case == "one":
        tr, labels = tr[:1], labels[:1]
    f = _npz(tmp_path / "bad.npz", tr, labels)
    assert main(["classifier-train", "--traces", f, "--out", str(tmp_path / "c.pt"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --traces") and f in err and len(err.strip().splitlines()) == 1
    assert re.search(expect, err), err
    assert not (tmp_path / "c.pt").exists()


def test_classifier_train_usage_errors(traces_npz, tmp_path, capsys):
    assert main(["classifier-train", "--traces", str(tmp_path / "none.npz"), "--out", str(tmp_path / "c.pt")]) == 2
    assert "--traces" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert main(["classifier-train", "--traces", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "c.pt")]) == 2
    assert "junk.npz" in capsys.readouterr().err
    assert main(["classifier-train", "--traces", str(traces_npz), "--out", str(tmp_path)]) == 2
    assert "--out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["classifier-train", "--traces", str(traces_npz), "--out", "c.pt", "--test-fraction", "1.5"])
    assert exc.value.code == 2 and "(0, 1)" in capsys.readouterr().err


def test_evaluate_always_is_the_default_and_scans_every_manipulation(capsys):
    args = ["evaluate", "--policy", "baseline", "--tip", "tip1", "--episodes", "6", "--seed", "2", "--quiet"]
    assert main(args) == 0
    a = _json(capsys)
    assert main(args + ["--scan-policy", "always"]) == 0
    b = _json(capsys)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b and a["scan_policy"] == "always" and a["scans_per_manipulation"] == 1.0
    assert "classifier" not in a and "scan_counts" not in a
    assert main(args + ["--fast"]) == 0  # fast mode observes without a frame, after every manipulation too
    assert _json(capsys)["scans_per_manipulation"] == 1.0


@pytest.mark.parametrize("mode", ["paper", "classifier"])
def test_evaluate_with_a_scan_policy_counts_its_scans(mode, classifier_file, capsys):
    assert main(["evaluate", "--policy", "baseline", "--tip", "tip1", "--episodes", "8", "--seed", "1", "--quiet",
                 "--scan-policy", mode, "--classifier", str(classifier_file)]) == 0
    out = _json(capsys)
    counts = out["scan_counts"]
    manipulations = round(out["mean_steps"] * out["episodes"])
    assert counts["decisions"] == manipulations
    assert out["scans_per_manipulation"] == pytest.approx(counts["scans"] / manipulations)
    assert 0.0 < out["scans_per_manipulation"] <= 1.0 and counts["episode_end"] >= 0
    assert out["classifier"] == {"loaded": str(classifier_file)} and out["scan_policy"] == mode
    if mode == "classifier":  # the CNN alone: neither the formula nor random scans
        assert counts["formula"] == counts["random"] == 0


def test_evaluate_paper_rule_pretrains_a_classifier_when_none_is_given(capsys):
    assert main(["evaluate", "--policy", "baseline", "--episodes", "4", "--seed", "0", "--quiet", "--fast",
                 "--scan-policy", "paper", "--classifier-traces", "60"]) == 0
    out = _json(capsys)
    assert out["classifier"]["n_traces"] == 60 and "accuracy" in out["classifier"]["held_out"]
    assert out["scan_counts"]["decisions"] == round(out["mean_steps"] * 4)


def test_evaluate_scan_policy_usage_errors(tmp_path, classifier_file, capsys):
    base = ["evaluate", "--policy", "baseline", "--episodes", "2", "--quiet"]
    assert main(base + ["--scan-policy", "classifier"]) == 2
    assert "--scan-policy classifier needs --classifier" in capsys.readouterr().err
    assert main(base + ["--scan-policy", "paper", "--classifier", str(tmp_path / "no.pt")]) == 2
    assert "--classifier" in capsys.readouterr().err
    assert main(base + ["--classifier", str(classifier_file)]) == 2
    assert "only used with --scan-policy paper, classifier or context" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert main(base + ["--scan-policy", "classifier", "--classifier", str(tmp_path / "junk.pt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --classifier") and "junk.pt" in err
    with pytest.raises(SystemExit) as exc:
        main(base + ["--scan-policy", "sometimes"])
    assert exc.value.code == 2 and "sometimes" in capsys.readouterr().err


class _StubContext:
    """Stands in for a loaded context classifier."""

    def predict_uncertainty(self, trace, start_nm, end_nm, adatom_nm, **_kw):
        return 0.5, 0.0


def test_skip_audit_makes_the_context_policy_calibrate_its_declared_successes(tmp_path, monkeypatch, capsys):
    import argparse

    from atomlib import cli_classifier

    ctx = tmp_path / "ctx.pt"
    ctx.write_bytes(b"stand-in")
    monkeypatch.setattr(cli_classifier, "_load_context", lambda path, option: _StubContext())
    args = argparse.Namespace(scan_policy="context", classifier=str(ctx), landing="hops", follow_classifier=None,
                              follow_threshold=0.9, skip_audit=0.03, seed=0)
    sp, note = cli_classifier.scan_policy_from_args(args)
    assert sp.audit.max_miss_rate == 0.03 and sp.audit.threshold() is None and note["skip_audit"] == 0.03
    sp, note = cli_classifier.scan_policy_from_args(argparse.Namespace(**{**vars(args), "skip_audit": None}))
    assert sp.audit is None and "skip_audit" not in note
    with pytest.raises(ValueError, match="max_miss_rate"):
        cli_classifier.scan_policy_from_args(argparse.Namespace(**{**vars(args), "skip_audit": 0.7}))
    base = ["evaluate", "--policy", "baseline", "--episodes", "2", "--quiet"]
    assert main(base + ["--scan-policy", "paper", "--skip-audit", "0.02"]) == 2
    assert "--skip-audit is only used with --scan-policy context" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(base + ["--scan-policy", "context", "--classifier", str(ctx), "--skip-audit", "2"])
    assert exc.value.code == 2 and "--skip-audit" in capsys.readouterr().err
