"""Shared pieces of the hostile-input tests: code-running pickles that leave a marker file, a hang guard."""

import builtins
import os
import pickle
import signal

import numpy as np
import pytest


class RunsShell:
    """Unpickling this runs ``touch MARKER`` through os.system."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class RunsExec:
    """Unpickling this runs Python through builtins.exec."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.exec, (f"open({self.marker!r}, 'w').close()",))


def evil_pickles(marker):
    """Pickles (every protocol of interest) whose loading would create ``marker``."""
    out = []
    for cls in (RunsShell, RunsExec):
        for proto in (0, 2, 4, 5):
            out.append(pickle.dumps(cls(marker), protocol=proto))
    return out


def npy_with_payload(path, payload: bytes):
    """A ``.npy`` file with an object-array header followed by ``payload`` (what numpy.save writes for a dict)."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        f.write(payload)


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "PWNED"
    yield m
    assert not m.exists(), "a planted object ran code"


@pytest.fixture(autouse=True)
def no_hang():
    """Every test here fails (instead of hanging the suite) after 30 s."""
    def boom(*_):
        raise TimeoutError("hung for 30 s")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(30)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)
