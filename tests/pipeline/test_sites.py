"""The sites stage's orientation fit per train-stage seed: the runs found, the movements read, the error against
the simulator's hidden lattice."""

import math

import numpy as np
import pandas as pd
import pytest

from atomlib.pipeline.sites import movements, orientation_metrics, train_run_logs
from atomlib.sim.microscope import SimulatedMicroscope


def test_the_train_stages_runs_are_found_in_seed_order(tmp_path):
    for d in ("run/log", "seeds/seed_11/run/log", "seeds/seed_2/run/log", "seeds/seed_5/other"):
        (tmp_path / d).mkdir(parents=True)
    (tmp_path / "seeds" / "notes").mkdir()
    assert train_run_logs(tmp_path, 1) == [(1, tmp_path / "run" / "log"), (2, tmp_path / "seeds/seed_2/run/log"),
                                           (11, tmp_path / "seeds/seed_11/run/log")]
    assert train_run_logs(tmp_path / "missing", 0) == [(0, tmp_path / "missing" / "run" / "log")]


def test_movements_are_the_scanned_rows_of_a_simulated_log_and_every_row_of_the_published_one():
    log = pd.DataFrame({"scanned": [True, False, True], "atom_before_x_nm": [0.0, 1.0, 2.0],
                        "atom_before_y_nm": [0.0, 0.0, 0.0], "atom_after_x_nm": [0.5, 9.0, 2.0],
                        "atom_after_y_nm": [0.1, 9.0, -0.2]})
    np.testing.assert_allclose(movements(log), [[0.5, 0.1], [0.0, -0.2]])
    assert movements(log, published=True).shape == (3, 2)


def _hops(orientation, n=400, seed=0):
    """Moves by one or two lattice vectors (length a along the close-packed rows of a lattice turned by
    ``orientation``), with noise."""
    rng = np.random.default_rng(seed)
    ang = orientation + rng.integers(0, 6, n) * math.pi / 3
    return 0.2885 * rng.integers(1, 3, n)[:, None] * np.c_[np.cos(ang), np.sin(ang)] + rng.normal(0, 0.01, (n, 2))


@pytest.mark.parametrize("sim_seed", [0, 3])
def test_the_error_is_against_the_seeds_own_hidden_lattice(sim_seed):
    truth = SimulatedMicroscope(seed=sim_seed).lattice.orientation_rad
    right = orientation_metrics(_hops(truth), "simulator", sim_seed)
    assert right["orientation_error_deg"] < 1.0 and right["movements_used"] > 300
    wrong = orientation_metrics(_hops(truth + math.radians(20)), "simulator", sim_seed)
    assert wrong["orientation_error_deg"] > 10.0


def test_too_few_movements_give_no_orientation_and_the_published_run_no_truth():
    none = orientation_metrics(np.zeros((3, 2)), "simulator", 0)
    assert none["orientation_deg"] is None and "orientation_error_deg" not in none and none["movements_used"] == 0
    pub = orientation_metrics(_hops(0.3), "published", None)
    assert pub["orientation_deg"] is not None and "true_orientation_deg" not in pub
