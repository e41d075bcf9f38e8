"""Fig. S3 from the physical trace model: one example of each kind of trace, moved and not moved."""

from __future__ import annotations

import numpy as np
import pytest

from atomlib.figures.traces import fig_s3_current_traces, trace_kind_examples


@pytest.fixture(scope="module")
def examples():
    return trace_kind_examples("tip2", seed=0)


def test_every_kind_moved_and_not_moved(examples):
    kinds = [e["kind"] for e in examples]
    assert len(set(kinds)) == len(kinds) == 6
    assert sum(e["moved"] for e in examples) == 3
    for e in examples:
        assert np.all(np.isfinite(e["trace"])) and e["trace"].size >= 64
        assert e["moved"] == (e["distance_nm"] > 0.1)
    small = next(e for e in examples if "one hop" in e["kind"])
    assert 0.1 < small["distance_nm"] < 0.25


def test_the_figure_puts_moved_left_and_stayed_right(examples):
    fig = fig_s3_current_traces([e["trace"] for e in examples], [e["distance_nm"] for e in examples],
                                probabilities=np.linspace(0.1, 0.9, len(examples)),
                                kinds=[e["kind"] for e in examples])
    axes = fig.axes
    assert len(axes) == 6
    left = [ax.get_title() for ax in axes[0::2]]
    assert all(e["kind"] in left for e in examples if e["moved"])
    with pytest.raises(ValueError, match="kinds"):
        fig_s3_current_traces([examples[0]["trace"]], [0.0], kinds=["a", "b"])
