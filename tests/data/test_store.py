"""The episode log: schema, append-only crash-safe store, reader (atomlib.data)."""

import math
import os

import numpy as np
import pandas as pd
import pytest

from atomlib.data import COLUMNS, EpisodeLog, column_names, episode_log_schema, make_row, read_episode_log
from atomlib.data.schema import validate_rows


def _row(episode, step, **kw):
    base = {
        "source": "sim", "episode": episode, "step": step, "tip": "tip1",
        "target_x_nm": 1.0, "target_y_nm": 0.5, "atom_before_x_nm": 0.0, "atom_before_y_nm": 0.0,
        "atom_after_x_nm": 0.9, "atom_after_y_nm": 0.4, "tip_start_x_nm": 0.0, "tip_start_y_nm": 0.0,
        "tip_end_x_nm": 1.1, "tip_end_y_nm": 0.55, "bias_mV": 15.0, "conductance_uA_per_V": 6.0,
        "reward": 0.5, "success": step == 1, "error_nm": 0.1, "terminated": step == 1, "truncated": False,
        "scanned": True,
    }
    base.update(kw)
    return base


def test_schema_columns_are_unique_and_carry_units():
    names = column_names()
    assert len(names) == len(set(names)) == len(COLUMNS)
    for must in ("episode", "step", "tip", "target_x_nm", "atom_before_x_nm", "atom_after_y_nm",
                 "true_atom_after_x_nm", "tip_start_x_nm", "tip_end_y_nm", "bias_mV", "conductance_uA_per_V",
                 "reward", "success", "error_nm", "scanned", "classifier_prob", "trace_samples"):
        assert must in names
    assert episode_log_schema().metadata[b"atomlib.episode_log.version"] == b"1"


def test_make_row_fills_missing_values_and_names_problems():
    r = make_row(_row(0, 0))
    assert math.isnan(r["classifier_prob"]) and math.isnan(r["true_atom_before_x_nm"])
    assert r["true_n_hops"] == -1
    with pytest.raises(ValueError, match="bogus"):
        make_row({**_row(0, 0), "bogus": 1})
    bad = _row(0, 0)
    del bad["bias_mV"]
    with pytest.raises(ValueError, match="bias_mV"):
        make_row(bad)
    with pytest.raises(ValueError, match="duplicate"):
        validate_rows([_row(0, 0), _row(0, 0)])


def test_append_and_read_round_trip(tmp_path):
    log = EpisodeLog(tmp_path / "log", durable=False)
    rng = np.random.default_rng(0)
    tr = [rng.normal(size=1500) * 1e-8, rng.normal(size=900) * 1e-8]
    log.append_episode([_row(0, 0), _row(0, 1)], tr)
    log.append_episode([_row(1, 0, success=True, terminated=True)], [None])
    df = read_episode_log(tmp_path / "log")
    assert isinstance(df, pd.DataFrame)
    assert list(df.columns) == column_names()
    assert df[["episode", "step"]].values.tolist() == [[0, 0], [0, 1], [1, 0]]
    assert df["trace_samples"].tolist() == [1500, 900, 0]
    assert df["classifier_prob"].isna().all()
    np.testing.assert_allclose(log.trace(0, 1), tr[1], rtol=1e-6)  # float32 storage
    assert log.traces(1) == {}
    assert log.episodes() == [0, 1] and len(log) == 2
    # a second handle sees the same log
    assert EpisodeLog(tmp_path / "log").episodes() == [0, 1]


def test_log_is_append_only(tmp_path):
    log = EpisodeLog(tmp_path, durable=False)
    log.append_episode([_row(3, 0)])
    with pytest.raises(ValueError, match="already"):
        log.append_episode([_row(3, 0)])
    with pytest.raises(ValueError, match="one episode"):
        log.append_episode([_row(4, 0), _row(5, 0)])
    assert log.read()["episode"].tolist() == [3]


def test_incomplete_writes_are_invisible_and_cleaned(tmp_path):
    log = EpisodeLog(tmp_path, durable=False)
    log.append_episode([_row(0, 0)])
    # what a process killed mid-write leaves behind: a temporary file (and maybe a trace without its rows)
    (tmp_path / "rows" / ".ep-00000001.parquet.tmp-999").write_bytes(b"PAR1 half a file")
    (tmp_path / "traces" / "ep-00000001.npz").write_bytes(b"partial")
    assert read_episode_log(tmp_path)["episode"].tolist() == [0]
    again = EpisodeLog(tmp_path)
    assert not list((tmp_path / "rows").glob(".*tmp*"))
    assert again.episodes() == [0]
    again.append_episode([_row(1, 0)], [np.ones(10)])  # the stray trace is replaced
    assert len(again.trace(1, 0)) == 10


def test_no_temporary_files_after_a_write(tmp_path):
    log = EpisodeLog(tmp_path)
    log.append_episode([_row(0, 0)], [np.zeros(5)])
    names = [p.name for p in tmp_path.rglob("*") if p.is_file()]
    assert sorted(names) == ["ep-00000000.npz", "ep-00000000.parquet"]


def test_supersede_moves_episodes_aside(tmp_path):
    log = EpisodeLog(tmp_path, durable=False)
    for e in range(5):
        log.append_episode([_row(e, 0)], [np.ones(3)])
    assert log.supersede(3) == [3, 4]
    assert log.episodes() == [0, 1, 2]
    assert read_episode_log(tmp_path)["episode"].tolist() == [0, 1, 2]
    kept = read_episode_log(tmp_path / "superseded" / "0")
    assert kept["episode"].tolist() == [3, 4]  # nothing deleted
    log.append_episode([_row(3, 0)])  # the episode can be run again
    assert log.supersede(10) == []


def test_reader_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="no episode log"):
        read_episode_log(tmp_path / "nothing")
    log = EpisodeLog(tmp_path, durable=False)
    assert read_episode_log(tmp_path).empty
    log.append_episode([_row(0, 0)])
    (tmp_path / "rows" / "ep-00000001.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(ValueError, match="ep-00000001"):
        read_episode_log(tmp_path)
    with pytest.raises(ValueError, match="unknown"):
        read_episode_log(tmp_path, columns=["nope"])


def test_columns_subset(tmp_path):
    log = EpisodeLog(tmp_path, durable=False)
    log.append_episode([_row(0, 0), _row(0, 1)])
    df = log.read(columns=["episode", "step", "reward"])
    assert list(df.columns) == ["episode", "step", "reward"] and len(df) == 2
    assert os.listdir(tmp_path / "rows") == ["ep-00000000.parquet"]
