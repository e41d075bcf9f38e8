"""Shared by the figure tests: figures closed after each test, and a reader of vertical marker lines."""

import matplotlib.pyplot as plt
import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture
def vlines_at():
    """x positions of the vertical lines (axvline) on an axes, sorted."""
    def at(ax):
        return sorted({float(line.get_xdata()[0]) for line in ax.lines
                       if len(set(np.asarray(line.get_xdata(), float))) == 1 and len(line.get_xdata()) == 2})
    return at
