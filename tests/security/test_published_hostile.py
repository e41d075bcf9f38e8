"""The published-data reader under hostile files: no crash of the process, no unbounded memory or time, every
bad file reported by name while its good neighbours are converted; bad records refused; old pickles read."""

import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from atomlib.data.published import PublishedDataError, convert_published, episode_to_rows, load_episode_file
from atomlib.data.store import EpisodeLog

from .conftest import npy_with_payload


def _episode(n_steps=2, seed=0):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-1, 1, 2)
    goal = start + np.array([1.0, 0.3])
    info0 = {"start_absolute_nm": start, "goal_absolute_nm": goal}
    actions, rewards, dones, infos = [], [], [], []
    for t in range(n_steps):
        after = goal + np.array([0.5, 0.0]) * (n_steps - t - 1)
        actions.append(np.array([0.0, 0.0, 0.5, 0.15, 0.8, 0.9]))
        rewards.append(np.float64(-1.0 + t))
        dones.append(t == n_steps - 1)
        infos.append({"current_series": rng.normal(6e-8, 1e-9, size=50), "atom_absolute_nm": after})
    return {"episode_start_info": {"info": info0},
            "transitions": {"action": actions, "reward": rewards, "done": dones, "info": infos}}


def _save(path, obj, protocol=4):
    npy_with_payload(path, pickle.dumps(np.array(obj, dtype=object), protocol=protocol))


class _Forge:
    """numpy's own reconstruction with a BUILD state claiming an object array over raw bytes (a pointer)."""

    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, (1,), np.dtype(object), False, b"\x41" * 8))


class _ForgeDtype:
    """A void dtype given an object field through its BUILD state, then an array of it over raw bytes."""

    def __reduce__(self):
        return (np.dtype, ("V8", False, True), (3, "|", None, ("f",), {"f": (np.dtype(object), 0)}, 8, 1, 0x3F))


class _ForgeStructured:
    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return (_reconstruct, (np.ndarray, (0,), b"b"), (1, (), _ForgeDtype(), False, b"\x41" * 8))


def _deep_key_pickle(depth=200_000):
    return b"\x80\x04}" + b")" + b"\x85" * depth + b"K\x01s."


def _memo_bomb(levels=4, width=1000):
    x = [0.0] * width
    for _ in range(levels - 1):
        x = [x] * width
    ep = _episode(1)
    ep["transitions"]["info"][0]["current_series"] = x
    return pickle.dumps(np.array(ep, dtype=object), protocol=4)


def _folder(tmp_path):
    d = tmp_path / "training_data"
    d.mkdir()
    _save(d / "00000.npy", _episode(2, 0))
    _save(d / "00002.npy", _episode(3, 2))
    return d


HOSTILE = {  # payloads of crafted .npy files
    "forged_object_array": lambda: pickle.dumps(_Forge(), protocol=4),
    "deep_tuple_key": _deep_key_pickle,
    "forged_structured_dtype": lambda: pickle.dumps({"episode_start_info": {}, "transitions": _ForgeStructured()},
                                                    protocol=4),
    "memo_bomb": _memo_bomb,
    "declared_terabyte": lambda: b"\x80\x04\x8e" + (10**12).to_bytes(8, "little") + b"abc",
}


def test_crafted_pickles_never_crash_the_process(tmp_path):
    """Run in a child process so that a segfault or stack overflow shows as a return code, not a dead suite."""
    d = _folder(tmp_path)
    for i, name in enumerate(["forged_object_array", "deep_tuple_key", "memo_bomb", "declared_terabyte",
                                  "forged_structured_dtype"], start=10):
        npy_with_payload(d / f"{i:05d}.npy", HOSTILE[name]())
    ep = _episode(1)
    ep["transitions"]["reward"] = [10**400]
    _save(d / "00020.npy", ep)
    ep = _episode(1)
    ep["transitions"]["info"] = np.zeros((1, 3))
    _save(d / "00021.npy", ep)
    ep = _episode(1)
    ep["episode_start_info"] = [1, 2]
    _save(d / "00022.npy", ep)
    code = textwrap.dedent(f"""
        import json, resource, time

        def peak_MiB():
            # This process's own high-water mark: Linux keeps ru_maxrss across execve, so in a child of a large
            # pytest process it reports the parent's size (1.1 GB late in the suite); VmHWM is the new image's.
            try:
                with open("/proc/self/status") as f:
                    return next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) / 1024
            except (OSError, StopIteration):
                return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

        t0 = time.perf_counter()
        from atomlib.data.published import convert_published
        from atomlib.data.store import EpisodeLog
        rep = convert_published({str(d)!r}, EpisodeLog({str(tmp_path / 'log')!r}, durable=False), progress=False)
        print(json.dumps({{"converted": rep.episodes_converted, "problems": rep.problems,
                          "wall_s": time.perf_counter() - t0,
                          "peak_MiB": peak_MiB()}}))
    """)
    res = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    assert res.returncode == 0, res.stderr[-2000:]
    import json

    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["converted"] == 2
    bad = {os.path.basename(f): why for f, why in out["problems"]}
    assert sorted(bad) == ["00010.npy", "00011.npy", "00012.npy", "00013.npy", "00014.npy", "00020.npy", "00021.npy",
                           "00022.npy"]
    assert "dtype 'V8' is refused" in bad["00014.npy"]
    assert "dtype" in bad["00010.npy"] or "object array" in bad["00010.npy"]
    assert "deeper than" in bad["00011.npy"]
    assert "more than" in bad["00012.npy"]
    assert "truncated or corrupt" in bad["00013.npy"]
    assert "reward" in bad["00020.npy"]
    for f, why in out["problems"]:
        assert os.path.basename(f) in why or "episode" in why
    assert out["wall_s"] < 20 and out["peak_MiB"] < 1024


@pytest.mark.parametrize("field, value, words", [
    ("action", [np.full(6, 50.0)], "within \\[-1, 1\\]"),
    ("action", [np.array([np.nan, 0, 0, 0, 0, 0])], "within \\[-1, 1\\]"),
    ("action", [np.array([np.inf, 0, 0, 0, 0, 0])], "within \\[-1, 1\\]"),
    ("reward", [np.nan], "reward must be one finite number"),
    ("reward", [1e300], "reward must be one finite number"),
    ("position", 1e300, "finite 2-vector"),
    ("trace", np.array([1.0, np.nan]), "finite 1-D trace"),
    ("trace", np.ones((3, 4)), "finite 1-D trace"),
    ("action", [np.array([1j, 0, 0, 0, 0, 0])], "action"),
])
def test_bad_records_are_refused_by_name(field, value, words):
    ep = _episode(1)
    tr = ep["transitions"]
    if field in ("action", "reward"):
        tr[field] = value
    elif field == "position":
        tr["info"][0]["atom_absolute_nm"] = np.array([value, 0.0])
    else:
        tr["info"][0]["current_series"] = value
    with pytest.raises((PublishedDataError, TypeError, ValueError), match=words):
        episode_to_rows(3, ep)


def test_one_bad_file_is_reported_and_its_neighbours_converted(tmp_path):
    d = _folder(tmp_path)
    ep = _episode(1)
    ep["transitions"]["action"] = [np.full(6, 50.0)]
    _save(d / "00001.npy", ep)
    rep = convert_published(d, EpisodeLog(tmp_path / "log", durable=False), progress=False)
    assert rep.episodes_converted == 2
    assert [os.path.basename(f) for f, _ in rep.problems] == ["00001.npy"]
    assert "episode 1 step 0: action must be finite and within [-1, 1]" in rep.problems[0][1]


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 5])
def test_old_and_new_protocol_pickles_of_plain_data_convert_to_the_same_rows(tmp_path, protocol):
    ref = tmp_path / "ref.npy"
    _save(ref, _episode(3, 7), protocol=4)
    other = tmp_path / "other.npy"
    _save(other, _episode(3, 7), protocol=protocol)
    a_rows, a_tr = episode_to_rows(5, load_episode_file(ref))
    b_rows, b_tr = episode_to_rows(5, load_episode_file(other))
    assert len(a_rows) == len(b_rows)
    for ra, rb in zip(a_rows, b_rows):
        assert ra.keys() == rb.keys()
        for k in ra:
            va, vb = np.asarray(ra[k]), np.asarray(rb[k])
            assert va.tobytes() == vb.tobytes(), k
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a_tr, b_tr))


def test_fifo_device_folder_and_oversized_files_are_reported_without_hanging(tmp_path):
    d = _folder(tmp_path)
    os.mkfifo(d / "00005.npy")
    (d / "00006.npy").mkdir()
    with open(d / "00007.npy", "wb") as f:  # a sparse 8 GiB file with a valid header
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        f.truncate(8 * 2**30)
    os.symlink("/dev/zero", d / "00008.npy")
    rep = convert_published(d, EpisodeLog(tmp_path / "log", durable=False), progress=False)
    assert rep.episodes_converted == 2
    bad = {os.path.basename(f): why for f, why in rep.problems}
    assert sorted(bad) == ["00005.npy", "00006.npy", "00007.npy", "00008.npy"]
    assert "not a regular file" in bad["00005.npy"] and "folder" in bad["00006.npy"]
    assert "-byte limit" in bad["00007.npy"] and "not a regular file" in bad["00008.npy"]


def test_episode_numbers_are_ascii_digits_only(tmp_path):
    from atomlib.data.published import find_episode_files

    d = _folder(tmp_path)
    _save(d / "\u0661\u0662\u0663\u0664\u0665.npy", _episode(1))  # Arabic-Indic digits
    _save(d / "00003.npy\n", _episode(1))
    assert [ep for ep, _ in find_episode_files(d)] == [0, 2]


def test_a_header_numpy_cannot_tokenize_is_a_named_error(tmp_path):
    """numpy falls back to tokenizing a header it cannot parse; an unbalanced one raises tokenize.TokenError,
    which must be reported like any other damaged file (found by the property test below)."""
    text = b"{'descr': '|O', 'fortran_order': F), }"
    header = text + b" " * (63 - len(text) - 10) + b"\n"
    p = tmp_path / "00000.npy"
    p.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + b"\x80\x05\x00")
    with pytest.raises(PublishedDataError, match="00000.npy: not a valid .npy file"):
        load_episode_file(p)
