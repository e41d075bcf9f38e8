# One stage per notebook; parameters from the matching params.yaml section (papermill -p).
# Executed notebooks land in reports/ (outputs, never inputs to a later stage).
stages:
  baseline:
    cmd: >-
      python -m atomlib.params params.yaml && mkdir -p reports figures metrics &&
      papermill -k atomlib --progress-bar notebooks/04_baseline.ipynb reports/04_baseline.ipynb
      -p seed ${base.seed} -p budget ${base.budget} -p ci_scale ${base.ci_scale}
      -p tips ${baseline.tips} -p episodes ${baseline.episodes} -p seeds ${baseline.seeds}
      -p tune_episodes ${baseline.tune_episodes}
    deps:
      - notebooks/04_baseline.ipynb
      - atomlib/env.py
      - atomlib/policies.py
      - atomlib/figures.py
      - atomlib/lattice.py
      - atomlib/vision.py
      - atomlib/sim
      - atomlib/drivers/base.py
    params:
      - base
      - baseline
    outs:
      - reports/04_baseline.ipynb:
          cache: false
      - figures/fig2d_baseline.png
      - figures/fig2d_baseline.pdf
    metrics:
      - metrics/baseline.json:
          cache: false
