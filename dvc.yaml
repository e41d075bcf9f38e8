# One stage per notebook (DESIGN.md's pipeline table); parameters from the matching params.yaml section
# (papermill -p). Executed notebooks land in reports/ (outputs, never inputs to a later stage).
# `make repro` = dvc repro; CI runs the same stages small: dvc exp run --set-param base.budget=ci
stages:
  ingest:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/01_ingest.ipynb reports/01_ingest.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale ${base.ci_scale}
      -p published_path ${ingest.published_path} -p n_traces ${ingest.n_traces} -p tips ${ingest.tips}
    deps:
    - notebooks/01_ingest.ipynb
    - data/raw
    - atomlib/pipeline.py
    - atomlib/classifier.py
    - atomlib/data
    - atomlib/figures.py
    - atomlib/env.py
    - atomlib/lattice.py
    - atomlib/vision.py
    - atomlib/sim
    - atomlib/drivers/base.py
    - atomlib/params.py
    params:
    - base
    - ingest
    outs:
    - reports/01_ingest.ipynb:
        cache: false
    - data/ingest
    - figures/fig1b_sites.png
    - figures/fig1b_sites.pdf
    - figures/fig1c_scan.png
    - figures/fig1c_scan.pdf
    metrics:
    - metrics/ingest.json:
        cache: false
  classifier:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/02_classifier.ipynb reports/02_classifier.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale
      ${base.ci_scale} -p epochs ${classifier.epochs} -p test_fraction ${classifier.test_fraction} -p channels ${classifier.channels}
    deps:
    - notebooks/02_classifier.ipynb
    - data/ingest
    - atomlib/pipeline.py
    - atomlib/classifier.py
    - atomlib/figures.py
    - atomlib/sim
    params:
    - base
    - classifier
    outs:
    - reports/02_classifier.ipynb:
        cache: false
    - data/classifier
    - figures/figS3_current_traces.png
    - figures/figS3_current_traces.pdf
    metrics:
    - metrics/classifier.json:
        cache: false
  train:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/03_train.ipynb reports/03_train.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale ${base.ci_scale}
      -p tip_schedule ${train.tip_schedule} -p episodes ${train.episodes} -p scan_policy ${train.scan_policy} -p random_scan_prob
      ${train.random_scan_prob}
    deps:
    - notebooks/03_train.ipynb
    - data/ingest
    - data/classifier
    - atomlib/agent
    - atomlib/pipeline.py
    - atomlib/analysis.py
    - atomlib/classifier.py
    - atomlib/figures.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/lattice.py
    - atomlib/vision.py
    - atomlib/sim
    - atomlib/drivers/base.py
    - atomlib/params.py
    params:
    - base
    - train
    outs:
    - reports/03_train.ipynb:
        cache: false
    - data/train
    - figures/fig2ab_training.png
    - figures/fig2ab_training.pdf
    - figures/fig2c_errors.png
    - figures/fig2c_errors.pdf
    - figures/figS4_site_probability.png
    - figures/figS4_site_probability.pdf
    - figures/figS5_agent_actions.png
    - figures/figS5_agent_actions.pdf
    - figures/figS6_bias_conductance.png
    - figures/figS6_bias_conductance.pdf
    - figures/figS7_tip_changes.png
    - figures/figS7_tip_changes.pdf
    - figures/figS8_actions_by_tip.png
    - figures/figS8_actions_by_tip.pdf
    metrics:
    - metrics/train.json:
        cache: false
    plots:
    - plots/train_curve.csv:
        cache: false
        x: episode
        y: rolling_success
        title: 'training: rolling mean over 100 episodes'
  baseline:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/04_baseline.ipynb reports/04_baseline.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale ${base.ci_scale}
      -p tips ${baseline.tips} -p episodes ${baseline.episodes} -p seeds ${baseline.seeds} -p tune_episodes ${baseline.tune_episodes}
      -p rl_episodes ${baseline.rl_episodes}
    deps:
    - notebooks/04_baseline.ipynb
    - data/train
    - atomlib/policies.py
    - atomlib/pipeline.py
    - atomlib/agent
    - atomlib/figures.py
    - atomlib/env.py
    - atomlib/lattice.py
    - atomlib/vision.py
    - atomlib/sim
    - atomlib/drivers/base.py
    - atomlib/params.py
    params:
    - base
    - baseline
    outs:
    - reports/04_baseline.ipynb:
        cache: false
    - figures/fig2de_baseline_vs_rl.png
    - figures/fig2de_baseline_vs_rl.pdf
    - figures/fig2f_baseline_tip_path.png
    - figures/fig2f_baseline_tip_path.pdf
    metrics:
    - metrics/baseline.json:
        cache: false
  sites:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/05_sites.ipynb reports/05_sites.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale ${base.ci_scale}
      -p window_nm ${sites.window_nm} -p bandwidth_nm ${sites.bandwidth_nm}
    deps:
    - notebooks/05_sites.ipynb
    - data/ingest
    - data/train
    - atomlib/planning/registry.py
    - atomlib/figures.py
    - atomlib/data
    - atomlib/sim
    params:
    - base
    - sites
    outs:
    - reports/05_sites.ipynb:
        cache: false
    - figures/fig3a_displacements.png
    - figures/fig3a_displacements.pdf
    metrics:
    - metrics/sites.json:
        cache: false
  kagome:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/06_kagome.ipynb reports/06_kagome.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale ${base.ci_scale}
      -p design ${kagome.design} -p agent_tip ${kagome.agent_tip} -p seeds ${kagome.seeds}
    deps:
    - notebooks/06_kagome.ipynb
    - data/train
    - atomlib/planning
    - atomlib/agent
    - atomlib/figures.py
    - atomlib/policies.py
    - atomlib/env.py
    - atomlib/lattice.py
    - atomlib/vision.py
    - atomlib/sim
    - atomlib/drivers/base.py
    - atomlib/params.py
    params:
    - base
    - kagome
    outs:
    - reports/06_kagome.ipynb:
        cache: false
    - data/kagome
    - figures/fig3c_kagome.png
    - figures/fig3c_kagome.pdf
    - figures/figS9_units.png
    - figures/figS9_units.pdf
    metrics:
    - metrics/kagome.json:
        cache: false
  supplement:
    cmd: python -m atomlib.params params.yaml && mkdir -p reports figures metrics plots data && papermill -k atomlib --progress-bar
      notebooks/07_supplement.ipynb reports/07_supplement.ipynb -p seed ${base.seed} -p budget ${base.budget} -p ci_scale
      ${base.ci_scale} -p co_episodes ${supplement.co_episodes} -p alt_episodes ${supplement.alt_episodes} -p alt_weight ${supplement.alt_weight}
      -p alt_tip ${supplement.alt_tip}
    deps:
    - notebooks/07_supplement.ipynb
    - atomlib/pipeline.py
    - atomlib/agent
    - atomlib/rewards.py
    - atomlib/analysis.py
    - atomlib/figures.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/lattice.py
    - atomlib/vision.py
    - atomlib/sim
    - atomlib/drivers/base.py
    - atomlib/params.py
    params:
    - base
    - supplement
    outs:
    - reports/07_supplement.ipynb:
        cache: false
    - data/supplement
    - figures/figS1_co_close.png
    - figures/figS1_co_close.pdf
    - figures/figS2_co_highbias.png
    - figures/figS2_co_highbias.pdf
    - figures/figS10_alternative_reward.png
    - figures/figS10_alternative_reward.pdf
    metrics:
    - metrics/supplement.json:
        cache: false
