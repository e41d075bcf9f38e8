"""The episode log's one row builder."""

import math

import numpy as np
import pytest

from atomlib.data.schema import column_names, make_row, row_from_step

STEP = {"target_nm": (1.0, 2.0), "atom_before_nm": np.array([0.0, 0.5]), "atom_after_nm": [0.9, 1.9],
        "tip_start_nm": (0.0, 0.5), "tip_end_nm": (1.1, 2.1), "bias_mV": 10.0, "conductance_uA_per_V": 6.0,
        "reward": 1.0, "success": True, "error_nm": 0.14, "terminated": True, "truncated": False, "scanned": True}


def test_pairs_are_split_into_columns_and_left_out_arguments_get_the_missing_values():
    row = make_row(row_from_step("sim", 3, 1, action=np.arange(6) / 10, **STEP))
    assert list(row) == column_names()
    assert (row["target_x_nm"], row["target_y_nm"], row["atom_before_y_nm"]) == (1.0, 2.0, 0.5)
    assert row["action_5"] == 0.5 and row["tip"] == "unknown" and row["n_scans"] == -1
    assert math.isnan(row["true_atom_before_x_nm"]) and math.isnan(row["classifier_prob"])


def test_an_unknown_position_is_nan_and_true_positions_come_as_a_pair():
    row = row_from_step("sim", 0, 0, true_atom_before_nm=(0.1, 0.2), true_atom_after_nm=None,
                        **{**STEP, "atom_after_nm": None})
    assert math.isnan(row["atom_after_x_nm"]) and math.isnan(row["true_atom_after_y_nm"])
    assert row["true_atom_before_y_nm"] == 0.2
    assert "action_0" not in row and "true_n_hops" not in row


def test_a_required_column_cannot_be_left_out():
    with pytest.raises(ValueError, match="reward"):
        make_row(row_from_step("sim", 0, 0, **{**STEP, "reward": None}))


def test_the_row_clock_reads_source_date_epoch_where_set_and_names_a_bad_value(monkeypatch):
    from atomlib.data.schema import wall_clock_s

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1234")
    assert wall_clock_s() == 1234.0
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "soon")
    with pytest.raises(ValueError, match="SOURCE_DATE_EPOCH='soon'"):
        wall_clock_s()
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    assert wall_clock_s() > 1.7e9
