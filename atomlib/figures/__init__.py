"""One function per paper figure: each takes data and returns a matplotlib Figure (never reads files).

The figures are grouped by what they show, one module each, so that a pipeline stage depends only on the figure
code it draws: :mod:`~atomlib.figures.sites` (Fig. 1b, 1c, 3a, S4), :mod:`~atomlib.figures.traces` (S3),
:mod:`~atomlib.figures.training` (2a–c, S1, S2, S5–S8), :mod:`~atomlib.figures.baseline` (2d–f),
:mod:`~atomlib.figures.build` (3c, S9), :mod:`~atomlib.figures.supplement` (S10); :mod:`~atomlib.figures.style`
saves them and writes the metrics.
"""

import matplotlib

# Figures are drawn off-screen (a stage, a test, a headless lab PC); a notebook's inline backend is kept.
matplotlib.use("Agg", force=False)
