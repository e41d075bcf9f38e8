"""The published-dataset reader, on small files written here in the paper's layout (PUBLISHED_DATA.md)."""

import os
import pickle

import numpy as np
import pytest

from atomlib.data.published import (
    PublishedDataError,
    convert_published,
    episode_to_rows,
    find_episode_files,
    load_episode_file,
)
from atomlib.data.store import EpisodeLog


def _episode(rng, n_steps=2, success=True):
    start = rng.uniform(-1, 1, 2)
    goal = start + np.array([1.0, 0.3])
    img = {"img_forward": rng.normal(size=(128, 128)), "img_backward": rng.normal(size=(128, 128)),
           "offset_nm": np.zeros(2), "len_nm": np.array([7.0, 7.0])}
    info0 = {"start_absolute_nm": start, "goal_absolute_nm": goal, "start_relative_nm": np.zeros(2),
             "goal_relative_nm": goal - start}
    actions, rewards, dones, infos = [], [], [], []
    atom = start
    for t in range(n_steps):
        last = t == n_steps - 1
        after = goal + (np.array([0.05, 0.0]) if (last and success) else np.array([0.5, 0.0]) * (n_steps - t))
        a = np.array([0.0, 0.0, 0.5, 0.15, 0.8, 0.9])
        actions.append(a)
        rewards.append(np.float64(1.0 if (last and success) else -1.0))
        dones.append(bool(last and success))
        infos.append({"current_series": rng.normal(6e-8, 1e-9, size=300), "d": 0.1, "start_nm": a[0:2] * 0.4,
                      "end_nm": a[2:4] * 2.0, "dist_destination": float(np.linalg.norm(after - goal)),
                      "atom_absolute_nm": after, "atom_relative_nm": after - start})
        atom = after
    tr = {"state": [np.zeros(4)] * n_steps, "action": actions, "next_state": [np.zeros(4)] * n_steps,
          "reward": rewards, "done": dones, "info": infos}
    start_info = {"img_info": img, "info": info0}
    # the same dict object under several keys, as in the real data
    return {"episode_start_info": start_info, "transitions": tr,
            "episode_end_info": {"img_info": img, "atom_absolute_nm": atom, "atom_relative_nm": atom - start}}


class Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/atomlib_pwned",))


def _write(folder, ep, obj):
    np.save(folder / f"{ep:05d}.npy", np.array(obj, dtype=object), allow_pickle=True)


@pytest.fixture
def published(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "raw" / "training_data"
    folder.mkdir(parents=True)
    for ep in (0, 1, 3):  # with a gap, as in the real data
        _write(folder, ep, _episode(rng, n_steps=ep % 3 + 1))
    _write(folder, 7, {"episode_start_info": {"info": {}}, "transitions": {"x": Evil()}})
    good = folder / "00001.npy"
    (folder / "00009.npy").write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])  # truncated
    (folder / "policy_checkpoint_20.pth").write_bytes(b"not an episode")
    return tmp_path / "raw"


def test_reader_converts_good_episodes_and_reports_bad_ones(published, tmp_path):
    assert [ep for ep, _ in find_episode_files(published)] == [0, 1, 3, 7, 9]
    log = EpisodeLog(tmp_path / "log", durable=False)
    rep = convert_published(published, log, progress=False)
    assert rep.episodes_converted == 3
    assert rep.rows == 1 + 2 + 1
    bad = {os.path.basename(f): why for f, why in rep.problems}
    assert set(bad) == {"00007.npy", "00009.npy"}
    assert "refusing to unpickle posix.system" in bad["00007.npy"] or "refusing to unpickle os.system" in bad["00007.npy"]
    assert "truncated" in bad["00009.npy"] or "corrupt" in bad["00009.npy"]
    assert not os.path.exists("/tmp/atomlib_pwned")
    df = log.read()
    assert sorted(df["episode"].unique()) == [0, 1, 3]
    assert (df["source"] == "published").all()
    # the actions' physical units: bias = a4·15 mV, conductance = a5·6 µA/V, tip end = a[2:4]·2 nm from the adatom
    assert df["bias_mV"].iloc[0] == pytest.approx(12.0)
    assert df["conductance_uA_per_V"].iloc[0] == pytest.approx(5.4)
    row = df[df.episode == 0].iloc[0]
    assert row["tip_end_x_nm"] - row["atom_before_x_nm"] == pytest.approx(1.0)
    assert row["success"] and row["terminated"] and row["error_nm"] == pytest.approx(0.05)
    assert len(log.trace(0, 0)) == 300
    # a rerun resumes: nothing converted twice
    rep2 = convert_published(published, log, progress=False)
    assert rep2.episodes_converted == 0 and len(log) == 3


def test_forbidden_object_is_refused_with_a_clear_error(published):
    with pytest.raises(PublishedDataError, match="refusing to unpickle"):
        load_episode_file(published / "training_data" / "00007.npy")


def test_non_object_npy_and_missing_keys_are_refused(tmp_path):
    np.save(tmp_path / "00000.npy", np.zeros(3))
    with pytest.raises(PublishedDataError, match="expected a pickled episode dict"):
        load_episode_file(tmp_path / "00000.npy")
    _write(tmp_path, 1, {"transitions": {}})
    with pytest.raises(PublishedDataError, match="lacks 'episode_start_info'"):
        load_episode_file(tmp_path / "00001.npy")


def test_unequal_transition_lengths_are_refused():
    ep = _episode(np.random.default_rng(1), n_steps=2)
    ep["transitions"]["reward"] = ep["transitions"]["reward"][:1]
    with pytest.raises(PublishedDataError, match="unequal lengths"):
        episode_to_rows(0, ep)


def test_missing_folder_is_reported(tmp_path):
    with pytest.raises(PublishedDataError, match="does not exist"):
        find_episode_files(tmp_path / "nope")


def test_pickle_protocol_numpy_scalars_are_allowed(tmp_path):
    ep = _episode(np.random.default_rng(2), n_steps=1)
    ep["transitions"]["reward"] = [np.float32(0.5)]
    _write(tmp_path, 4, ep)
    data = load_episode_file(tmp_path / "00004.npy")
    assert float(data["transitions"]["reward"][0]) == pytest.approx(0.5)
    assert pickle.HIGHEST_PROTOCOL >= 3


def test_ingest_stage_uses_the_published_data_when_present(published, tmp_path):
    """The pipeline's ingest converts the published folder, labels its traces from the scanned positions and
    reports the files it could not read; the simulator is not used."""
    from atomlib.pipeline.ingest import ingest, load_trace_dataset

    out = ingest(tmp_path / "ingest", published_path=str(published), n_traces=10_000, progress=False)
    assert out["source"] == "published"
    assert out["episodes"] == 3 and out["rows"] == 1 + 2 + 1
    assert sorted(os.path.basename(p) for p, _ in out["problems"]) == ["00007.npy", "00009.npy"]
    ds = load_trace_dataset(tmp_path / "ingest" / "traces.npz")
    assert len(ds) == out["n_traces"] == 4 and ds.meta["source"] == "published"
    assert EpisodeLog(tmp_path / "ingest" / "episodes").episodes() == [0, 1, 3]
