"""Property tests: malformed params files, checkpoints, pickles and published files either load or raise the
reader's own error naming the file — never another exception, a crash, a hang or code execution."""

import io
import os
import pickle
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from atomlib import params
from atomlib.agent import CheckpointError, SACConfig, Trainer
from atomlib.agent.checkpoint import load_checkpoint, load_env_state
from atomlib.agent.toy import PointReachEnv
from atomlib.data.published import convert_published
from atomlib.data.safeload import UnsafeFileError, restricted_loads
from atomlib.data.store import EpisodeLog

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SETTINGS = settings(max_examples=50, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _mutate(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for kind, pos, val in edits:
        if not b:
            break
        i = pos % len(b)
        if kind == 0:
            b[i] = val
        elif kind == 1:
            del b[i:i + 1 + val % 16]
        else:
            b[i:i] = bytes([val]) * (1 + val % 8)
    return bytes(b)


EDITS = st.lists(st.tuples(st.integers(0, 2), st.integers(0, 2**31), st.integers(0, 255)), min_size=1, max_size=8)
YAML_BITS = st.sampled_from(["&a ", "*a", "<<: ", "{", "}", "[", "]", ": ", "\n", "  ", "- ", "!!python/object ",
                             "\x00", "\x1b", "seed", "base:", "1e400", "'", '"', "~", "? ", "|", "%YAML 1.1\n"])


@SETTINGS
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), YAML_BITS), min_size=1, max_size=10))
def test_malformed_params_files_raise_params_error(tmp_path, edits):
    with open(os.path.join(ROOT, "params.yaml"), encoding="utf-8") as f:
        text = f.read()
    for pos, bit in edits:
        i = pos % (len(text) + 1)
        text = text[:i] + bit + text[i:]
    p = tmp_path / "params.yaml"
    p.write_text(text, encoding="utf-8")
    try:
        params.load(p)
    except params.ParamsError as exc:
        assert str(exc)


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    Trainer(PointReachEnv(), SACConfig(hidden_sizes=(4,)), seed=0, out_dir=d, checkpoint_every=1,
            durable=False).run(1, progress=False)
    return (d / "checkpoint.pt").read_bytes()


@SETTINGS
@given(edits=EDITS)
def test_damaged_checkpoints_raise_checkpoint_error(tmp_path, checkpoint_bytes, edits):
    p = tmp_path / "checkpoint.pt"
    p.write_bytes(_mutate(checkpoint_bytes, edits))
    try:
        ck = load_checkpoint(p)
        load_env_state(ck, str(p), PointReachEnv.__module__)
    except CheckpointError as exc:
        assert str(p) in str(exc)


@pytest.fixture(scope="module")
def env_blob(checkpoint_bytes):
    return torch.load(io.BytesIO(checkpoint_bytes), weights_only=True)["env_pickle"]


@SETTINGS
@given(edits=EDITS)
def test_damaged_env_pickles_raise_unsafe_file_error(env_blob, edits):
    try:
        restricted_loads(_mutate(env_blob, edits), "blob", ("atomlib.agent.toy", "gymnasium.spaces."))
    except UnsafeFileError as exc:
        assert str(exc).startswith("blob: ")


PLAIN = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5) | st.binary(max_size=5),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=3), kids, max_size=4)
    | st.tuples(kids, kids), max_leaves=20)


def _good_episode():
    info0 = {"start_absolute_nm": np.zeros(2), "goal_absolute_nm": np.array([1.0, 0.0])}
    info = {"current_series": np.linspace(0, 1, 20), "atom_absolute_nm": np.array([0.5, 0.0])}
    return {"episode_start_info": {"info": info0},
            "transitions": {"action": [np.full(6, 0.5)], "reward": [np.float64(-1.0)], "done": [False],
                            "info": [info]}}


def _converts_or_reports(payload: bytes) -> None:
    """A folder of a good episode and ``payload`` as a second: the good one converts, the other converts or is
    reported by name."""
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "training_data"
        folder.mkdir()
        good = io.BytesIO()
        np.lib.format.write_array_header_1_0(good, {"descr": "|O", "fortran_order": False, "shape": ()})
        good.write(pickle.dumps(np.array(_good_episode(), dtype=object), protocol=4))
        (folder / "00000.npy").write_bytes(good.getvalue())
        (folder / "00001.npy").write_bytes(payload)
        rep = convert_published(folder, EpisodeLog(Path(d) / "log", durable=False), progress=False)
        assert rep.episodes_converted + len(rep.problems) == 2
        assert all(f.endswith("00001.npy") and "00001.npy" in why for f, why in rep.problems)


def _npy(obj, protocol: int) -> bytes:
    b = io.BytesIO()
    np.lib.format.write_array_header_1_0(b, {"descr": "|O", "fortran_order": False, "shape": ()})
    b.write(pickle.dumps(np.array(obj, dtype=object), protocol=protocol))
    return b.getvalue()


@SETTINGS
@given(junk=PLAIN, where=st.sampled_from(["action", "reward", "done", "info", "current_series", "atom",
                                          "start", "transitions", "episode_start_info"]),
       protocol=st.integers(0, 5))
def test_published_episodes_with_junk_values_convert_or_are_reported_by_name(junk, where, protocol):
    ep = _good_episode()
    tr, info = ep["transitions"], ep["transitions"]["info"][0]
    if where in ("action", "reward", "done", "info"):
        tr[where] = [junk]
    elif where == "current_series":
        info["current_series"] = junk
    elif where == "atom":
        info["atom_absolute_nm"] = junk
    elif where == "start":
        ep["episode_start_info"]["info"]["start_absolute_nm"] = junk
    else:
        ep[where] = junk
    _converts_or_reports(_npy(ep, protocol))


@SETTINGS
@given(edits=EDITS, protocol=st.integers(0, 5))
def test_damaged_published_files_convert_or_are_reported_by_name(edits, protocol):
    _converts_or_reports(_mutate(_npy(_good_episode(), protocol), edits))
