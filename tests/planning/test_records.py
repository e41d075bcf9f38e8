"""The builder's records: build_state.json round trip and older files."""

import json

import numpy as np
import pytest

from atomlib.planning.records import BuildConfig, BuildState, PlanningClock
from atomlib.planning.registry import RegistryEstimate
from atomlib.vision import BlobReference


def _state():
    reg = RegistryEstimate(0.3, (0.1, -0.2), 0.288, 0.9, 40, (30, 10, 0), 0.01, "positions")
    return BuildState(
        design="kagome_unit", center_nm=[0.0, 0.0], config={"max_segment_nm": 2.0},
        sites_nm=np.array([[0.1, 0.2], [1.0, 1.5]]), ideal_sites_nm=np.array([[0.1, 0.2], [1.0, 1.5]]),
        atoms_nm=np.array([[0.0, 0.0]]), clusters_nm=np.zeros((0, 2)), drift_nm=np.array([0.01, -0.02]),
        blob_reference=BlobReference(0.11, 0.3), registry=reg, manipulations=3, scans=5, planning_s=0.5,
        planning_wall_s=0.6, placement={"moves_lower_bound": 4}, moves=[{"n": 0, "kind": "site"}],
        events=["resumed"], status="building", site_attempts=np.array([1, 0]))


def test_state_round_trips_through_its_file_with_version_first(tmp_path):
    st = _state()
    st.write(tmp_path / BuildState.FILE)
    raw = json.loads((tmp_path / BuildState.FILE).read_text())
    assert next(iter(raw)) == "version" and raw["version"] == 1
    back = BuildState.read(tmp_path / BuildState.FILE)
    assert back.to_json() == st.to_json()
    assert back.registry == st.registry and back.blob_reference == st.blob_reference


def test_an_older_state_without_clusters_wall_time_or_attempts_still_reads():
    raw = _state().to_json()
    for k in ("clusters_nm", "planning_wall_s", "site_attempts"):
        raw.pop(k)
    st = BuildState.from_json(raw)
    assert st.clusters_nm.shape == (0, 2)
    assert st.planning_wall_s == st.planning_s
    assert st.site_attempts.tolist() == [0, 0]


def test_planning_clock_adds_up():
    clock = PlanningClock(1.0, 2.0)
    with clock:
        sum(range(1000))
    assert clock.cpu_s >= 1.0 and clock.wall_s >= 2.0


def test_config_refuses_a_clearance_above_the_safety_radius():
    with pytest.raises(ValueError, match="clearance_nm"):
        BuildConfig(clearance_nm=0.7, safety_radius_nm=0.6)
