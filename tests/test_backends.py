"""End to end: the env and the baseline policy through each real driver on its emulator behave like the
simulator itself; ``open_backend``; the microscope notebook."""

from __future__ import annotations

import math
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from atomlib.backends import BACKENDS, DRY_RUNS, command_mode, dry_run_log, open_backend
from atomlib.drivers.createc import CreatecMicroscope
from atomlib.drivers.nanonis import NanonisMicroscope
from atomlib.env import AtomManipulationEnv
from atomlib.instrument import GroundTruth, Microscope, ScanRegion
from atomlib.policies import baseline_policy, evaluate_policy
from atomlib.sim.microscope import SimulatedMicroscope

ROOT = Path(__file__).resolve().parents[1]
DRIVERS = tuple(name for name in BACKENDS if name.endswith("-emulator"))  # the real drivers on the twins


def _evaluate(backend: str, episodes: int, seed: int, tip: str = "tip1") -> dict:
    scope = open_backend(backend, tip=tip, seed=seed)
    try:
        env = AtomManipulationEnv(backend=scope)
        return evaluate_policy(baseline_policy(), env, episodes, seed, progress=False)
    finally:
        scope.close()


def _tolerance(p1: float, p2: float, n: int) -> float:
    """Three standard errors of the difference of two independent success rates over n episodes each, plus
    one episode's worth (1/n) for the discreteness; the pooled rate is floored at 2/n so a run of all
    successes still leaves room."""
    p = min(max((p1 + p2) / 2, 2 / n), 1 - 2 / n)
    return 3 * math.sqrt(2 * p * (1 - p) / n) + 1 / n


@pytest.mark.slow
@pytest.mark.parametrize("backend", DRIVERS)
def test_baseline_success_through_each_driver_matches_the_simulator(backend):
    # 40 episodes per backend on the same sample (seed). The runs are not independent (same seed), so
    # treating them as independent makes the tolerance conservative: ≈ 0.20 at p ≈ 0.9, while a broken
    # conversion (sign, unit, pixel origin) sends the success rate to ≈ 0.
    n, seed = 40, 7
    direct = _evaluate("sim", n, seed)
    through = _evaluate(backend, n, seed)
    tol = _tolerance(direct["success_rate"], through["success_rate"], n)
    assert abs(direct["success_rate"] - through["success_rate"]) <= tol, (direct, through, tol)
    assert direct["success_rate"] > 0.6 and through["success_rate"] > 0.6
    assert abs(direct["mean_steps"] - through["mean_steps"]) < 1.0


@pytest.mark.parametrize("backend", DRIVERS)
def test_a_few_episodes_run_through_each_driver(backend):
    res = _evaluate(backend, 4, 1)
    assert res["episodes"] == 4 and 0 <= res["success_rate"] <= 1 and res["mean_steps"] >= 1


@pytest.mark.parametrize("backend", DRIVERS)
def test_driver_sees_the_same_adatom_as_the_simulator(backend):
    sim = SimulatedMicroscope(tip="tip1", seed=4, hazards=False, drift_nm_per_h=0.0)
    scope = open_backend(backend, sim=sim)
    try:
        env = AtomManipulationEnv(backend=scope)
        obs, info = env.reset(seed=4)
        truth = sim.true_adatom_positions_nm()[0]
        assert np.linalg.norm(info["adatom_nm"] - truth) < 0.05  # vision on the driver's scan, nm
        obs, r, term, trunc, info = env.step(env.physical_to_action((0, 0), (0.8, 0.0), 10.0, 6.0))
        moved = sim.true_adatom_positions_nm()[0]
        assert np.linalg.norm(info["adatom_nm"] - moved) < 0.05
        assert moved[0] - truth[0] > 0.4  # the adatom followed the tip along +x
    finally:
        scope.close()


# -- open_backend --------------------------------------------------------------------------------------------


def test_unknown_backend_lists_the_allowed_ones():
    with pytest.raises(
        ValueError,
        match="unknown backend 'omicron'; allowed: sim, createc, nanonis, createc-emulator, nanonis-emulator",
    ):
        open_backend("omicron")


def test_unknown_keyword_lists_the_allowed_ones():
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['hots'\]; allowed: .*'host'"):
        open_backend("nanonis", hots="x")


def test_dry_run_is_for_hardware_backends_only():
    with pytest.raises(ValueError, match="dry_run applies to the hardware backends"):
        open_backend("sim", dry_run=True)


@pytest.mark.parametrize("name", BACKENDS)
def test_every_backend_opens_and_implements_the_protocol(name):
    kw = {"dry_run": True} if name in DRY_RUNS else {}
    scope = open_backend(name, seed=0, **kw)
    try:
        assert isinstance(scope, Microscope)
        assert isinstance(scope, GroundTruth) == (name == "sim")  # drivers never claim to know the truth
        scan = scope.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
        assert scan.forward_nm.shape == (128, 128)
        m = scope.lateral_manipulation((0.0, 0.0), (0.5, 0.0), 10.0, 6.0)
        assert len(m.current_A) == len(m.tip_x_nm) == len(m.time_s) > 1
    finally:
        scope.close()
        scope.close()  # idempotent


@pytest.mark.parametrize("name", DRY_RUNS)
def test_every_dry_run_logs_what_it_would_send(name):
    scope = open_backend(name, dry_run=True, seed=0)
    try:
        before = len(dry_run_log(scope))
        scope.scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
        assert len(dry_run_log(scope)) > before
    finally:
        scope.close()
    with pytest.raises(ValueError, match="is not a dry run"):
        dry_run_log(open_backend("sim", seed=0))


def test_emulator_backend_options_reach_driver_and_emulator():
    scope = open_backend("nanonis-emulator", seed=0, scan_pixels=64, imaging_current_A=50e-12, timeout_s=0.5)
    try:
        assert isinstance(scope, NanonisMicroscope) and scope.options.imaging_current_A == 50e-12
        # the emulator scans 64 pixels (the driver refuses a frame of another size)
        assert scope.scan(ScanRegion((0.0, 0.0), 7.0, 64), 500.0).forward_nm.shape == (64, 64)
        assert scope.client.timeout_s == 0.5
        port = scope.client.address[1]
    finally:
        scope.close()
    with pytest.raises(OSError):  # close() stopped the emulator it started
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
    c = open_backend("createc-emulator", seed=0, ramp_steps_per_decade=3)
    assert isinstance(c, CreatecMicroscope) and c.options.ramp_steps_per_decade == 3
    assert c.options.poll_interval_s == 0.0


# -- the notebook --------------------------------------------------------------------------------------------


def _kernel() -> str:
    from jupyter_client.kernelspec import KernelSpecManager

    return "atomlib" if "atomlib" in KernelSpecManager().find_kernel_specs() else "python3"


@pytest.mark.slow
# The default (Createc, dry run) and a Nanonis dry run; the emulator backends run through the same cells in
# the tests above.
@pytest.mark.parametrize("params", [{}, {"backend": "nanonis", "episodes": 2}])
def test_microscope_notebook_runs(tmp_path, params):
    pm = pytest.importorskip("papermill")
    src = ROOT / "notebooks" / "microscope.ipynb"
    shutil.copy(src, tmp_path / src.name)
    out = tmp_path / "out.ipynb"
    pm.execute_notebook(
        str(tmp_path / src.name),
        str(out),
        parameters=params,
        kernel_name=_kernel(),
        progress_bar=False,
        cwd=str(tmp_path),
    )
    text = out.read_text()
    assert "success_rate" in text
    if params.get("backend", "createc") in ("createc", "nanonis"):
        assert "commands logged, none sent" in text and "dry run" in text


@pytest.mark.slow
def test_microscope_notebook_refuses_to_arm_without_its_commissioning_record(tmp_path):
    pm = pytest.importorskip("papermill")
    src = ROOT / "notebooks" / "microscope.ipynb"
    shutil.copy(src, tmp_path / src.name)
    with pytest.raises(pm.PapermillExecutionError, match="no commissioning record at"):
        pm.execute_notebook(str(tmp_path / src.name), str(tmp_path / "out.ipynb"),
                            parameters={"backend": "nanonis", "record": "missing.json"}, kernel_name=_kernel(),
                            progress_bar=False, cwd=str(tmp_path))
    assert "ARMED" not in (tmp_path / "out.ipynb").read_text().replace("**ARMED**", "")  # never armed


def test_command_mode_tells_dry_run_from_armed_and_simulator():
    dry = open_backend("createc", dry_run=True)
    emulated = open_backend("createc-emulator")
    sim = open_backend("sim")
    try:
        assert [command_mode(s) for s in (dry, emulated, sim)] == ["DRY-RUN", "ARMED", "SIMULATOR"]
    finally:
        for s in (dry, emulated, sim):
            s.close()
