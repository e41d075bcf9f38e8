"""The simulator beside the published data (atomlib.fidelity), end to end on small published-format files."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from atomlib import fidelity
from atomlib.classifier_data import TraceDataset
from atomlib.pipeline.ingest import ingest
from tests.notebook_cells import run_notebook_code
from tests.published_writer import write_published


@pytest.fixture(scope="module")
def published_ingest(tmp_path_factory):
    """Published-format episodes under raw/, converted by the ingest stage into ingest/."""
    root = tmp_path_factory.mktemp("fidelity")
    flags = write_published(root / "raw", n_episodes=8, n_steps=4, seed=3)
    summary = ingest(root / "data" / "ingest", published_path=str(root / "raw"), progress=False)
    assert summary["source"] == "published"
    return root, np.array(flags)


@pytest.fixture(scope="module")
def result(published_ingest):
    root, _ = published_ingest
    real, left = fidelity.read_manipulations(root / "data" / "ingest" / "episodes")
    return fidelity.compare_with_simulator(real, seed=1, max_traces=40, epochs=1, left_out=left)


def test_published_manipulations_keep_their_labels_and_settings(published_ingest, result):
    _, flags = published_ingest
    real = result.real
    assert len(real) == flags.size == 32
    np.testing.assert_array_equal(real.table["moved"].to_numpy(), flags)
    assert real.table["bias_mV"].between(6.0, 15.0).all() and real.table["conductance_uA_per_V"].between(3.0, 6.0).all()
    # every replayed manipulation keeps the commanded settings of its published row
    sim = result.sim
    assert len(sim) == 32 and result.left_out == {"published": 0, "simulator_refused": 0}
    np.testing.assert_allclose(sim.table["bias_mV"].to_numpy(), real.table["bias_mV"].to_numpy())


def test_metrics_put_both_sets_side_by_side(published_ingest, result):
    _, flags = published_ingest
    m = result.metrics()
    json.dumps(m, allow_nan=False)  # the metrics file is strict JSON
    assert m["skipped"] is False and m["n"] == {"published": 32, "simulator": 32}
    spike = m["features"]["spike_height_rel"]
    # the written traces: 1 % white noise, hops as +30 % spikes
    assert 0.25 < spike["moved"]["published"]["median"] < 0.4
    assert spike["stayed"]["published"]["median"] < 0.1
    assert m["features"]["noise_rel"]["stayed"]["published"]["median"] == pytest.approx(0.01, rel=0.25)
    assert spike["moved"]["published"]["n"] + spike["stayed"]["published"]["n"] == 32
    for f in fidelity.FEATURES:
        for cls in ("moved", "stayed"):
            ks = m["features"][f][cls]["ks"]
            assert ks is None or 0.0 <= ks <= 1.0
    assert m["distance"]["published"]["moved_fraction"] == pytest.approx(flags.mean())
    assert len(m["distance"]["published"]["density"]) == len(m["distance"]["edges_nm"]) - 1
    spec = m["noise_spectrum"]
    assert len(spec["published"]["stayed"]) == len(spec["frequency_per_sample"]) == fidelity.SPECTRUM_SEGMENT_SAMPLES // 2 + 1
    for col in ("by_bias_mV", "by_conductance_uA_per_V"):
        assert sum(m[col]["published"]["n"]) == 32 and sum(m[col]["simulator"]["n"]) == 32
    cross = m["cross_training"]
    assert set(cross) == {"n_train", "train_published", "train_simulator"}
    for tr in ("published", "simulator"):
        assert set(cross[f"train_{tr}"]) == {"test_published", "test_simulator"}
        assert all(v["n"] >= 1 for v in cross[f"train_{tr}"].values())


def test_trace_features_measure_spike_height_and_noise():
    rng = np.random.default_rng(0)
    x = 5e-8 * (1 + 0.02 * rng.standard_normal(400))
    x[200:203] += 5e-8 * 0.5
    f = fidelity.trace_features([x, -x]).iloc[0]
    assert f["samples"] == 400 and f["spike_height_rel"] == pytest.approx(0.5, abs=0.08)
    assert f["noise_rel"] == pytest.approx(0.02, rel=0.2)
    # negative bias: the same trace sign-flipped has the same features
    np.testing.assert_allclose(fidelity.trace_features([-x]).to_numpy(), fidelity.trace_features([x]).to_numpy())
    with pytest.raises(ValueError, match="trace 1"):
        fidelity.trace_features([x, np.full(100, np.nan)])


def test_noise_spectrum_of_white_noise_is_flat_at_its_variance():
    rng = np.random.default_rng(1)
    sigma = 0.01
    traces = [1e-8 * (1 + sigma * rng.standard_normal(640)) for _ in range(30)]
    freq, p = fidelity.noise_spectrum(traces + [np.ones(10)])  # too short: left out
    assert freq[0] == 0.0 and freq[-1] == 0.5
    # one-sided density of white noise at sampling rate 1: 2σ²
    assert np.median(p[2:-2]) == pytest.approx(2 * sigma**2, rel=0.15)
    assert fidelity.noise_spectrum([np.ones(10)])[1] is None


def _table(n, bias_mV=10.0):
    return pd.DataFrame({"displacement_nm": np.zeros(n), "moved": np.zeros(n, bool), "success": np.zeros(n, bool),
                         "bias_mV": np.full(n, bias_mV), "conductance_uA_per_V": np.full(n, 4.0),
                         "start_x_nm": 0.0, "start_y_nm": 0.0, "end_x_nm": 1.0, "end_y_nm": 0.0,
                         "target_x_nm": 0.9, "target_y_nm": 0.0})


def test_replay_counts_what_the_simulator_refuses_and_is_seeded():
    rng = np.random.default_rng(2)
    t = pd.concat([_table(4), _table(1, bias_mV=0.2)], ignore_index=True)  # 0.2 mV: below the safety limits
    real = fidelity.Manipulations("published", t, [1e-8 * (1 + 0.01 * rng.standard_normal(200)) for _ in range(5)])
    a, refused = fidelity.replay_on_simulator(real, tips=["tip2"], seed=4)
    b, _ = fidelity.replay_on_simulator(real, tips=["tip2"], seed=4)
    assert refused == 1 and len(a) == 4
    pd.testing.assert_frame_equal(a.table, b.table)
    assert all(np.array_equal(x, y) for x, y in zip(a.traces, b.traces))
    with pytest.raises(ValueError, match="2 traces"):
        fidelity.Manipulations("x", _table(3), [np.ones(40)] * 2)


def test_cross_train_needs_two_named_sets():
    rng = np.random.default_rng(3)
    tr = [rng.normal(1e-8, 1e-10, 100) for _ in range(6)]
    ds = TraceDataset(tr, np.arange(6) % 2 == 0, meta={"source": "published"})
    with pytest.raises(ValueError, match="different"):
        fidelity.cross_train(ds, ds)
    tiny = TraceDataset(tr[:1], [True], meta={"source": "simulator"})
    with pytest.raises(ValueError, match="at least 2"):
        fidelity.cross_train(ds, tiny)


# -- the supplement notebook's fidelity section ----------------------------------------------------------------
def _run_section(folder, monkeypatch):
    monkeypatch.chdir(folder)
    run_notebook_code("07_supplement", {"budget": "ci", "ci_scale": 0.01, "fidelity_epochs": 1},
                      from_heading="## The simulator beside the published data")
    assert (Path("figures") / "fidelity_sim_vs_published.png").stat().st_size > 1000
    assert (Path("figures") / "fidelity_sim_vs_published.pdf").exists()
    return json.loads((Path("metrics") / "fidelity.json").read_text())


def test_notebook_section_writes_the_metrics_from_published_files(published_ingest, monkeypatch):
    root, flags = published_ingest
    m = _run_section(root, monkeypatch)
    assert m["skipped"] is False and m["n"]["published"] == flags.size
    assert m["n"]["simulator"] == 32  # the CI budget's minimum of 40 replays covers all 32


def test_notebook_section_says_why_it_skipped_without_the_published_data(tmp_path, monkeypatch):
    ingest(tmp_path / "data" / "ingest", published_path=str(tmp_path / "raw"), n_traces=20, progress=False)
    m = _run_section(tmp_path, monkeypatch)
    assert m["skipped"] is True and set(m) == {"skipped", "reason"}
    assert "simulator" in m["reason"] and "raw" in m["reason"]
