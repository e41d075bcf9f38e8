"""Tests of atomlib.classifier and atomlib.classifier_data: the CNN, labelled data, checkpoints, bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from atomlib.classifier import (
    ClassifierConfig,
    MovementClassifier,
    MovementCNN,
    classification_metrics,
)
from atomlib.classifier_data import (
    TraceDataset,
    dataset_from_arrays,
    labels_from_positions,
    simulate_labelled_traces,
)
from atomlib.sim.trace import synth_current_trace
from atomlib.traces import (
    INPUT_SAMPLES,
    MIN_TRACE_SAMPLES,
    EmpiricalFormula,
    TraceError,
    standardise_trace,
)

torch.set_num_threads(1)  # a test machine of 2 shared cores

SMALL = ClassifierConfig(channels=4, epochs=3)


def _trace(n=1500, hops=(), seed=0, bias_mV=10.0, g=6.0):
    return synth_current_trace(n, list(hops), bias_mV, g, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def data():
    return simulate_labelled_traces(1500, seed=11)


@pytest.fixture(scope="module")
def trained(data):
    train, test = data.split(0.2, seed=0)
    clf = MovementClassifier(SMALL, seed=3)
    clf.fit(train)
    return clf, test


# -- architecture ---------------------------------------------------------------------------------------------
def test_architecture_is_the_papers():
    net = MovementCNN(ClassifierConfig(channels=8))
    convs = [m for m in net.features if isinstance(m, torch.nn.Conv1d)]
    pools = [m for m in net.features if isinstance(m, torch.nn.MaxPool1d)]
    drops = [m for m in net.features if isinstance(m, torch.nn.Dropout)]
    assert [(c.kernel_size, c.stride) for c in convs] == [((64,), (2,))] * 2
    assert [(p.kernel_size, p.stride) for p in pools] == [(4, 2)] * 2
    assert [d.p for d in drops] == [0.1, 0.1]
    # order: conv → (activation) → pool → dropout, twice, then one linear layer
    kinds = [type(m).__name__ for m in net.features]
    assert kinds == ["Conv1d", "ReLU", "MaxPool1d", "Dropout"] * 2
    assert convs[0].in_channels == 1 and convs[0].out_channels == 8 and convs[1].out_channels == 8
    # 2048 → conv 993 → pool 495 → conv 216 → pool 107
    assert MovementCNN.feature_samples(ClassifierConfig()) == 107
    assert net.head.in_features == 8 * 107 and net.head.out_features == 1
    out = net(torch.zeros(5, INPUT_SAMPLES))
    assert out.shape == (5,)


@pytest.mark.parametrize("channels", [1, 3, 16])
def test_channel_count_is_a_parameter(channels):
    net = MovementCNN(ClassifierConfig(channels=channels))
    assert net.features[0].out_channels == channels and net.head.in_features == channels * 107


def test_training_hyperparameters_are_the_papers():
    c = ClassifierConfig()
    assert (c.learning_rate, c.batch_size, c.input_samples) == (1e-3, 64, 2048)
    clf = MovementClassifier(seed=0)
    assert isinstance(clf.optimizer, torch.optim.Adam)
    assert clf.optimizer.param_groups[0]["lr"] == 1e-3


@pytest.mark.parametrize("bad", [{"channels": 0}, {"dropout": 1.0}, {"learning_rate": -1.0},
                                 {"threshold": 1.0}, {"long_traces": "pad"}, {"input_samples": 100}])
def test_bad_config_raises(bad):
    with pytest.raises(ValueError, match="ClassifierConfig"):
        ClassifierConfig(**bad)


# -- preprocessing --------------------------------------------------------------------------------------------
def test_negative_bias_trace_is_classified_like_its_mirror(trained):
    clf, _ = trained
    tr = _trace(1500, hops=[0.4], seed=5)
    np.testing.assert_allclose(standardise_trace(-tr), standardise_trace(tr))
    assert clf.predict_proba(-tr) == pytest.approx(clf.predict_proba(tr), abs=1e-6)


@pytest.fixture(scope="module")
def idealised():
    """The CNN trained on idealised traces (one clean spike per hop): for what is about the plumbing."""
    rng = np.random.default_rng(5)
    traces, labels = [], []
    for i in range(1200):
        k = int(rng.integers(1, 6)) if i % 2 else 0
        traces.append(synth_current_trace(int(rng.integers(800, 2800)), np.sort(rng.uniform(0.05, 0.95, k)), 10.0,
                                          6.0, rng))
        labels.append(k > 0)
    clf = MovementClassifier(replace(SMALL, epochs=6), seed=3)
    clf.fit(traces, np.array(labels))
    return clf


def test_long_trace_hop_at_the_end_is_seen_with_windows_not_truncation(idealised):
    clf = idealised
    trunc = MovementClassifier(replace(clf.config, long_traces="truncate"), seed=0)
    trunc.model.load_state_dict(clf.model.state_dict())
    hits_w = 0
    for s in range(10):
        tr = _trace(2800, hops=[0.82, 0.86, 0.9], seed=100 + s)  # every hop lies beyond sample 2048
        hits_w += clf.predict(tr)
        # truncation keeps only the first 2048 samples: it never sees the hops, and is less sure of a move
        assert trunc.predict_proba(tr) < clf.predict_proba(tr) - 0.1, s
    assert hits_w >= 9


# -- inference ------------------------------------------------------------------------------------------------
def test_held_out_accuracy_tpr_tnr(trained):
    clf, test = trained
    m = clf.evaluate(test.traces, test.labels)
    assert m["n_moved"] > 50 and m["n_stayed"] > 50
    # Simulated traces are as hard as the paper's (docs/TRACES.md): the paper's CNN reaches 80 ± 5 % on 10 000
    # of them (benchmarks/bench_paper_cnn.py); this 4-channel, 3-epoch one on 1 200 must still learn: better
    # than always saying "stayed" (the majority, 54 % here) and finding a fair share of the moves.
    majority = max(m["n_moved"], m["n_stayed"]) / m["n"]
    assert m["accuracy"] >= majority + 0.05 and m["tpr"] >= 0.3 and m["tnr"] >= 0.6, m


def test_inference_is_in_eval_mode_and_deterministic(trained):
    clf, test = trained
    clf.model.train()  # left in training mode by someone: dropout must still be off at inference
    a = clf.predict_proba(test.traces[:20])
    b = clf.predict_proba(test.traces[:20])
    np.testing.assert_array_equal(a, b)
    assert not clf.model.training
    one = clf.predict_proba(test.traces[3])
    assert isinstance(one, float) and one == pytest.approx(a[3], abs=1e-6)
    assert isinstance(clf.predict(test.traces[3]), bool)
    # a 2-D array is a batch of rows
    rows = np.stack([_trace(1000, seed=s) for s in range(3)])
    assert clf.predict_proba(rows).shape == (3,)


def test_same_seed_same_classifier(data):
    small = data.subset(np.arange(300))
    cfg = ClassifierConfig(channels=2, epochs=1)
    a, b, c = MovementClassifier(cfg, seed=1), MovementClassifier(cfg, seed=1), MovementClassifier(cfg, seed=2)
    state = torch.get_rng_state()
    for clf in (a, b, c):
        clf.fit(small)
    assert torch.equal(state, torch.get_rng_state())  # the global torch generator is left alone
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k])
    assert any(not torch.equal(v, c.model.state_dict()[k]) for k, v in a.model.state_dict().items())


def test_update_continues_training_and_learns_a_new_shape():
    """Continued training: a "tip" whose hops dip instead of spiking is learnt from new labelled traces."""
    rng = np.random.default_rng(0)

    def dips(n, moved):
        out = []
        for _ in range(n):
            tr = synth_current_trace(1200, [], 10.0, 6.0, rng)
            if moved:
                c = int(rng.integers(100, 1100))
                tr[c:c + 8] *= 0.5  # a drop the pretraining never showed
            out.append(tr)
        return out

    # a fast-adapting rate for a new trace shape (a tip change); the default 1e-4 favours stability
    clf = MovementClassifier(ClassifierConfig(channels=4, epochs=2, update_epochs=4, update_learning_rate=1e-3), seed=0)
    clf.fit(simulate_labelled_traces(400, seed=1))
    test_x = dips(60, True) + dips(60, False)
    test_y = np.r_[np.ones(60, bool), np.zeros(60, bool)]
    before = clf.evaluate(test_x, test_y)["accuracy"]
    x = dips(150, True) + dips(150, False)
    y = np.r_[np.ones(150, bool), np.zeros(150, bool)]
    rep = clf.update(x, y)
    assert clf.n_updates == 1 and rep["n_new"] == 300 and rep["n_replayed"] == 400  # all it remembers (< 3 × 300)
    after = clf.evaluate(test_x, test_y)["accuracy"]
    assert after > before + 0.2 and after >= 0.85, (before, after)


# -- bad input ------------------------------------------------------------------------------------------------
BAD = {
    "empty": (np.array([], dtype=float), "0 samples"),
    "one sample": (np.array([1e-8]), "1 samples"),
    "too short": (np.full(MIN_TRACE_SAMPLES - 1, 1e-8) + np.arange(MIN_TRACE_SAMPLES - 1) * 1e-12, "samples"),
    "nan": (np.r_[np.full(500, 6e-8), np.nan, np.full(500, 6e-8)], "non-finite"),
    "inf": (np.r_[np.full(500, 6e-8), np.inf], "non-finite"),
    "int dtype": (np.arange(1000), "floating-point dtype"),
    "bool dtype": (np.ones(1000, bool), "floating-point dtype"),
    "complex": (np.ones(1000, complex), "floating-point dtype"),
    "column": (np.ones((1000, 1)) * 6e-8, "samples"),  # a 2-D column is 1000 one-sample traces
    "3-D": (np.ones((2, 3, 1000)), "shape"),
    "flat": (np.full(1000, 6e-8), "flat"),
    "strings": (np.array(["a"] * 100), "floating-point dtype"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_traces_raise_a_clear_error(name, trained):
    clf, _ = trained
    trace, msg = BAD[name]
    with pytest.raises(TraceError, match=msg):
        clf.predict_proba(trace)
    if np.ndim(trace) == 1:
        with pytest.raises(TraceError, match=msg):
            EmpiricalFormula(4.0).predict(trace)


def test_a_bad_trace_in_a_batch_is_named(trained):
    clf, _ = trained
    batch = [_trace(800), _trace(900), np.r_[_trace(600), np.nan]]
    with pytest.raises(TraceError, match="trace 2: .*non-finite"):
        clf.predict_proba(batch)
    with pytest.raises(TraceError, match="empty batch"):
        clf.predict_proba([])
    with pytest.raises(TraceError, match="numpy array or a sequence"):
        clf.predict_proba("trace.npy")


# -- data -----------------------------------------------------------------------------------------------------
def test_simulated_labels_come_from_the_displacement(data):
    assert len(data) == 1500
    np.testing.assert_array_equal(data.labels, data.distances_nm > 0.1)
    assert 0.3 < data.labels.mean() < 0.8  # both classes well represented
    # moved ⇔ hops, bar the rare chain that comes back to where it started
    agree = np.mean(data.labels == (data.n_hops > 0))
    assert agree > 0.99
    assert set(np.unique(data.tips)) == {"tip1", "tip2", "tip3"}
    lengths = np.array([len(t) for t in data.traces])
    assert lengths.min() >= 64 and (lengths > INPUT_SAMPLES).any()


def test_simulated_data_is_seeded():
    a = simulate_labelled_traces(30, seed=4)
    b = simulate_labelled_traces(30, seed=4)
    c = simulate_labelled_traces(30, seed=5)
    assert all(np.array_equal(x, y) for x, y in zip(a.traces, b.traces))
    np.testing.assert_array_equal(a.labels, b.labels)
    assert not all(len(x) == len(y) and np.array_equal(x, y) for x, y in zip(a.traces, c.traces))


def test_published_traces_hook():
    trs = [_trace(900, hops=[0.5], seed=1), _trace(1200, seed=2)]
    ds = dataset_from_arrays(trs, distances_nm=[0.17, 0.01], source="published")
    np.testing.assert_array_equal(ds.labels, [True, False])
    assert ds.meta["source"] == "published"
    ds2 = dataset_from_arrays(trs, [1, 0])
    np.testing.assert_array_equal(ds2.labels, [True, False])
    with pytest.raises(ValueError, match="one label per trace"):
        dataset_from_arrays(trs, [1])
    with pytest.raises(ValueError, match="0/1"):
        dataset_from_arrays(trs, [2, 0])
    with pytest.raises(TraceError, match="trace 1"):
        dataset_from_arrays([trs[0], np.array([1.0])], [1, 0])
    with pytest.raises(ValueError, match="labels or distances_nm"):
        dataset_from_arrays(trs)
    np.testing.assert_array_equal(labels_from_positions([[0, 0], [1, 1]], [[0.166, 0], [1.05, 1]]), [True, False])


def test_dataset_split_and_concat(data):
    a, b = data.split(0.25, seed=1)
    assert len(a) + len(b) == len(data) and len(b) == 375
    joined = TraceDataset.concat([a, b])
    assert len(joined) == len(data) and joined.labels.sum() == data.labels.sum()
    with pytest.raises(ValueError, match="entries"):
        TraceDataset([np.zeros(3)], np.array([True, False]))


def test_metrics():
    m = classification_metrics([1, 1, 0, 0, 1], [1, 0, 0, 0, 1])
    assert m["accuracy"] == pytest.approx(0.8) and m["tpr"] == 1.0 and m["tnr"] == pytest.approx(2 / 3)
    assert classification_metrics([0, 0], [0, 0])["tpr"] is None


# -- checkpoints ----------------------------------------------------------------------------------------------
def test_save_load_round_trip(trained, tmp_path):
    clf, test = trained
    path = clf.save(tmp_path / "sub" / "clf.pt")
    back = MovementClassifier.load(path)
    assert back.config == clf.config and back.n_trained == clf.n_trained
    np.testing.assert_allclose(back.predict_proba(test.traces[:30]), clf.predict_proba(test.traces[:30]), atol=1e-6)
    same = MovementClassifier(clf.config, seed=9)
    same.load_weights(path)
    np.testing.assert_allclose(same.predict_proba(test.traces[:5]), clf.predict_proba(test.traces[:5]), atol=1e-6)
    assert sorted(p.name for p in path.parent.iterdir()) == ["clf.pt"]  # no temporary file left behind


_PICKLE_BYTES = """
import hashlib, pickle, sys
from atomlib.classifier import MovementClassifier
clf = MovementClassifier(seed=0)
print(hashlib.md5(pickle.dumps(clf, protocol=pickle.HIGHEST_PROTOCOL)).hexdigest())
"""


def test_a_pickled_classifier_is_the_same_bytes_in_two_processes():
    # a pickled torch tensor carries a per-process storage key; a checkpoint's env holds the classifier
    import subprocess
    import sys

    runs = [subprocess.run([sys.executable, "-c", _PICKLE_BYTES], capture_output=True, text=True, check=True).stdout
            for _ in range(2)]
    assert runs[0] == runs[1] and len(runs[0].strip()) == 32


def test_a_pickled_classifier_predicts_and_trains_on_as_the_original(trained):
    import pickle

    from atomlib.data.safeload import restricted_loads

    _, test = trained
    clf = MovementClassifier(SMALL, seed=5)
    clf.fit(test.traces[:60], test.labels[:60], epochs=1)  # Adam has moments now
    before = torch.get_rng_state()
    back = restricted_loads(pickle.dumps(clf), "classifier", ("atomlib.classifier",))  # no torch class inside
    assert torch.equal(torch.get_rng_state(), before)
    np.testing.assert_array_equal(back.predict_proba(test.traces[:20]), clf.predict_proba(test.traces[:20]))
    one, two = (c.update(test.traces[60:100], test.labels[60:100], epochs=2) for c in (clf, back))
    assert one == two
    for p, q in zip(clf.model.parameters(), back.model.parameters()):
        assert torch.equal(p, q)


def test_a_failed_save_keeps_the_previous_file(trained, tmp_path, monkeypatch):
    clf, _ = trained
    path = clf.save(tmp_path / "clf.pt")
    before = path.read_bytes()

    def broken(obj, f):
        f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        clf.save(path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["clf.pt"]


def test_load_mismatch_and_garbage_raise(trained, tmp_path):
    clf, _ = trained
    path = clf.save(tmp_path / "clf.pt")
    other = MovementClassifier(ClassifierConfig(channels=clf.config.channels + 1), seed=0)
    with pytest.raises(ValueError, match="another architecture.*channels: file 4 vs this 5"):
        other.load_weights(path)
    with pytest.raises(FileNotFoundError, match="no classifier file"):
        MovementClassifier.load(tmp_path / "missing.pt")
    raw = tmp_path / "raw.pt"
    torch.save(clf.model.state_dict(), raw)  # a bare state dict, like the paper's published checkpoints
    with pytest.raises(ValueError, match="not an atomlib classifier file"):
        MovementClassifier.load(raw)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable classifier file"):
        MovementClassifier.load(junk)


# -- Fig. S3 --------------------------------------------------------------------------------------------------
def test_fig_s3_draws_traces_with_their_distances(data):
    import matplotlib.pyplot as plt

    from atomlib.figures.traces import fig_s3_current_traces

    fig = fig_s3_current_traces(data.traces[:4], data.distances_nm[:4], probabilities=[0.1, 0.9, 0.5, 0.2])
    assert len(fig.axes) == 4
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert all("d = " in t and "P(moved)" in t for t in texts)
    assert any("moved" in t for t in texts)
    line = fig.axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), data.traces[0] * 1e9)  # drawn in nA
    plt.close(fig)
    with pytest.raises(ValueError, match="distances_nm"):
        fig_s3_current_traces(data.traces[:2], [0.1])
    with pytest.raises(ValueError, match="at least one"):
        fig_s3_current_traces([], [])


def test_checkpoint_keeps_memory_and_optimizer_for_continued_training(trained, tmp_path):
    clf, test = trained
    path = clf.save(tmp_path / "full.pt")
    back = MovementClassifier.load(path)
    assert len(back._mem_x) == len(clf._mem_x) > 0 and back._mem_y == clf._mem_y
    np.testing.assert_allclose(back._mem_x[0], clf._mem_x[0], atol=2e-3)  # stored as float16
    step = lambda o: [int(s["step"]) for s in o.state_dict()["state"].values()]
    assert step(back.optimizer) == step(clf.optimizer) and step(clf.optimizer)[0] > 0
    rep = back.update(test.traces[:20], test.labels[:20])
    assert rep["n_replayed"] == 60  # replay_ratio × new, from the restored memory
    lean = clf.save(tmp_path / "lean.pt", include_memory=False)
    assert lean.stat().st_size < path.stat().st_size
    assert MovementClassifier.load(lean)._mem_x == []


def test_load_or_pretrain_saves_then_loads(tmp_path, monkeypatch):
    from atomlib import classifier as C

    calls = []
    real = C.pretrain_classifier

    def counting(**kw):
        calls.append(kw)
        return real(**kw)

    monkeypatch.setattr(C, "pretrain_classifier", counting)
    path = tmp_path / "clf.pt"
    clf, note = C.load_or_pretrain(path, n_traces=40, seed=0)
    assert note["n_traces"] == 40 and path.is_file() and len(calls) == 1
    again, note2 = C.load_or_pretrain(path)
    assert note2 == {"loaded": str(path)} and len(calls) == 1
    tr = simulate_labelled_traces(3, seed=5).traces
    assert [clf.predict_proba(t) for t in tr] == pytest.approx([again.predict_proba(t) for t in tr])
