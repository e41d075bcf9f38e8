# One section per pipeline stage (same name as the stage and its notebook) plus `base`.
# `base.budget: ci` shrinks every stage to a smoke-size run (CI: `dvc exp run -S base.budget=ci`).
base:
  seed: 0
  backend: sim
  budget: full
  ci_scale: 0.05

baseline:
  tips: tip1,tip2,tip3
  episodes: 2000
  seeds: 2
  tune_episodes: 300
