"""No file atomlib reads runs code: a code-running object planted in every blob of every file type is refused,
naming the file, and its marker never appears."""

import io
import json
import os
import pickle

import numpy as np
import pytest
import torch

from atomlib.agent import CheckpointError, SACConfig, Trainer
from atomlib.agent.checkpoint import load_checkpoint, load_env_state
from atomlib.agent.toy import PointReachEnv
from atomlib.data.published import PublishedDataError, load_episode_file
from atomlib.data.safeload import UnsafeFileError, restricted_loads
from atomlib.data.store import EpisodeLog, read_episode_log, read_trace_file
from atomlib.planning.designs import BuildError
from atomlib.planning.sim_build import run_build

from .conftest import RunsShell, evil_pickles, npy_with_payload

SMALL = SACConfig(hidden_sizes=(8,))


def _run_folder(tmp_path):
    d = tmp_path / "run"
    Trainer(PointReachEnv(), SMALL, seed=0, out_dir=d, checkpoint_every=2, durable=False).run(2, progress=False)
    return d


def _rewrite_checkpoint(d, **changes):
    p = d / "checkpoint.pt"
    ck = torch.load(p, weights_only=True)
    ck.update(changes)
    buf = io.BytesIO()
    torch.save(ck, buf)
    p.write_bytes(buf.getvalue())
    return p


def test_restricted_loads_refuses_every_code_running_pickle(marker):
    for blob in evil_pickles(marker):
        with pytest.raises(UnsafeFileError, match="somefile: refusing to unpickle"):
            restricted_loads(blob, "somefile")
        with pytest.raises(UnsafeFileError, match="refusing to unpickle"):
            restricted_loads(blob, "somefile", ("atomlib.sim.", "atomlib.env"))


def test_checkpoint_env_blob_never_runs_on_resume(tmp_path, marker):
    d = _run_folder(tmp_path)
    for blob in evil_pickles(marker):
        p = _rewrite_checkpoint(d, env_pickle=blob)
        with pytest.raises(CheckpointError, match=f"checkpoint {p}: env_pickle: refusing to unpickle"):
            Trainer(PointReachEnv(), SMALL, seed=0, out_dir=d, resume=True, checkpoint_every=2, durable=False)


def test_checkpoint_container_with_a_pickle_is_refused(tmp_path, marker):
    d = tmp_path / "r"
    d.mkdir()
    torch.save({"format": "atomlib.sac-checkpoint", "x": RunsShell(marker)}, d / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="checkpoint .*checkpoint.pt is corrupt or not an atomlib checkpoint"):
        load_checkpoint(d)


def test_the_environments_own_state_still_round_trips(tmp_path):
    d = _run_folder(tmp_path)
    ck = load_checkpoint(d)
    env = load_env_state(ck, str(d), PointReachEnv.__module__)
    assert type(env) is PointReachEnv


def test_wrong_history_type_is_a_checkpoint_error(tmp_path):
    d = _run_folder(tmp_path)
    _rewrite_checkpoint(d, history=[1, 2, 3])
    with pytest.raises(CheckpointError, match="'history' must be a dict of lists"):
        load_checkpoint(d)


def test_build_microscope_pickle_never_runs(tmp_path, marker):
    out = tmp_path / "build"
    out.mkdir()
    for blob in evil_pickles(marker):
        (out / "microscope.pkl").write_bytes(blob)
        with pytest.raises(BuildError, match=f"cannot resume: {out / 'microscope.pkl'}: refusing to unpickle"):
            run_build("line10", out_dir=out, resume=True, progress=False)
    # plain data of the wrong shape is refused too, naming the file
    (out / "microscope.pkl").write_bytes(pickle.dumps({"microscope": [1, 2], "manipulations": 0}))
    with pytest.raises(BuildError, match="does not hold a saved SimulatedMicroscope"):
        run_build("line10", out_dir=out, resume=True, progress=False)


def test_run_json_holding_a_pickle_is_refused(tmp_path, marker):
    d = _run_folder(tmp_path)
    (d / "run.json").write_bytes(pickle.dumps(RunsShell(marker)))
    with pytest.raises(CheckpointError, match="run.json is unreadable"):
        Trainer(PointReachEnv(), SMALL, seed=0, out_dir=d, resume=True, checkpoint_every=2, durable=False)
    (d / "run.json").write_text(json.dumps([{"__reduce__": ["os.system", "touch x"]}]))
    with pytest.raises(CheckpointError, match="must hold a JSON object"):
        Trainer(PointReachEnv(), SMALL, seed=0, out_dir=d, resume=True, checkpoint_every=2, durable=False)


def test_episode_log_trace_and_row_files_never_run(tmp_path, marker):
    log = EpisodeLog(tmp_path / "log", durable=False)
    from atomlib.data.schema import row_from_step

    row = row_from_step("sim", 0, 0, tip="tip1", target_nm=np.zeros(2), atom_before_nm=np.zeros(2),
                        atom_after_nm=np.ones(2), tip_start_nm=np.zeros(2), tip_end_nm=np.ones(2), bias_mV=1.0,
                        conductance_uA_per_V=1.0, action=np.zeros(6), reward=0.0, success=False, error_nm=1.0,
                        terminated=False, truncated=True, scanned=True, n_scans=1, trace_samples=3)
    log.append_episode([row], [np.ones(3)])
    trace_file = tmp_path / "log" / "traces" / "ep-00000000.npz"
    # a trace file whose member is a pickled object array
    buf = io.BytesIO()
    np.savez(buf, s0=np.array([RunsShell(marker)], dtype=object))
    trace_file.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match=f"trace file {trace_file} is unreadable"):
        log.traces(0)
    trace_file.write_bytes(pickle.dumps(RunsShell(marker)))
    with pytest.raises(ValueError, match=f"trace file {trace_file} is unreadable"):
        read_trace_file(trace_file)
    row_file = tmp_path / "log" / "rows" / "ep-00000000.parquet"
    row_file.write_bytes(pickle.dumps(RunsShell(marker)))
    with pytest.raises(ValueError, match="ep-00000000.parquet is unreadable or off-schema"):
        read_episode_log(tmp_path / "log")


def test_published_files_never_run(tmp_path, marker):
    for i, blob in enumerate(evil_pickles(marker)):
        p = tmp_path / f"{i:05d}.npy"
        npy_with_payload(p, blob)
        with pytest.raises(PublishedDataError, match=f"{p}: refusing to unpickle"):
            load_episode_file(p)
    # hidden inside an otherwise plausible episode dict
    p = tmp_path / "00099.npy"
    np.save(p, np.array({"episode_start_info": {}, "transitions": [RunsShell(marker)]}, dtype=object),
            allow_pickle=True)
    with pytest.raises(PublishedDataError, match="refusing to unpickle"):
        load_episode_file(p)


def test_env_blob_that_is_not_bytes_is_refused(tmp_path):
    d = _run_folder(tmp_path)
    p = _rewrite_checkpoint(d, env_pickle=[1, 2])
    with pytest.raises(CheckpointError, match=f"checkpoint {p}: env_pickle: expected pickled bytes"):
        load_env_state(load_checkpoint(p), str(p))
    assert os.path.exists(p)
