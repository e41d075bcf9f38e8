# One stage per notebook (DESIGN.md's pipeline table). Each cmd is `python -m atomlib.stage NAME`: it validates
# params.yaml, then runs notebooks/NN_NAME.ipynb under papermill with base.{seed,budget,ci_scale} and the NAME
# section as typed parameters (nothing is pasted into a shell line); the executed notebook lands in reports/.
# The atomlib entries of each stage's deps are derived from what its notebook can import (function-level imports
# included): `python -m atomlib.stage --write` rewrites them, `--check` (run by the tests) fails when one is missing.
# `make repro` = dvc repro; CI runs the same stages small in a temporary copy: dvc exp run --temp -S base.budget=ci
stages:
  ingest:
    cmd: python -m atomlib.stage ingest
    deps:
    - notebooks/01_ingest.ipynb
    - data/raw
    - atomlib/__init__.py
    - atomlib/classifier_data.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/scan_image.py
    - atomlib/figures/sites.py
    - atomlib/figures/style.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/ingest.py
    - atomlib/pipeline/outputs.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/traces.py
    - atomlib/vision.py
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
    cmd: python -m atomlib.stage classifier
    deps:
    - notebooks/02_classifier.ipynb
    - data/ingest
    - atomlib/__init__.py
    - atomlib/classifier.py
    - atomlib/classifier_data.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/style.py
    - atomlib/figures/traces.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/ingest.py
    - atomlib/pipeline/outputs.py
    - atomlib/pipeline/seeds.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/torch_state.py
    - atomlib/traces.py
    - atomlib/vision.py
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
    cmd: python -m atomlib.stage train
    deps:
    - notebooks/03_train.ipynb
    - data/ingest
    - data/classifier
    - atomlib/__init__.py
    - atomlib/agent/__init__.py
    - atomlib/agent/checkpoint.py
    - atomlib/agent/curves.py
    - atomlib/agent/frame.py
    - atomlib/agent/networks.py
    - atomlib/agent/reexplore.py
    - atomlib/agent/replay.py
    - atomlib/agent/sac.py
    - atomlib/agent/train.py
    - atomlib/analysis.py
    - atomlib/classifier.py
    - atomlib/classifier_context.py
    - atomlib/classifier_data.py
    - atomlib/context_data.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/scan_image.py
    - atomlib/figures/sites.py
    - atomlib/figures/style.py
    - atomlib/figures/training.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/ingest.py
    - atomlib/pipeline/outputs.py
    - atomlib/pipeline/seeds.py
    - atomlib/pipeline/training.py
    - atomlib/pipeline/training_seeds.py
    - atomlib/policies.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/torch_state.py
    - atomlib/traces.py
    - atomlib/vision.py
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
  pretrain:
    cmd: python -m atomlib.stage pretrain
    deps:
    - notebooks/03_pretrain.ipynb
    - atomlib/__init__.py
    - atomlib/agent/__init__.py
    - atomlib/agent/checkpoint.py
    - atomlib/agent/context.py
    - atomlib/agent/curves.py
    - atomlib/agent/excitation.py
    - atomlib/agent/frame.py
    - atomlib/agent/networks.py
    - atomlib/agent/online_landing.py
    - atomlib/agent/pretrain.py
    - atomlib/agent/reexplore.py
    - atomlib/agent/replay.py
    - atomlib/agent/sac.py
    - atomlib/agent/train.py
    - atomlib/analysis.py
    - atomlib/classifier.py
    - atomlib/classifier_context.py
    - atomlib/classifier_data.py
    - atomlib/context_data.py
    - atomlib/data/__init__.py
    - atomlib/data/safeload.py
    - atomlib/data/schema.py
    - atomlib/data/store.py
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/pretrain.py
    - atomlib/figures/style.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/outputs.py
    - atomlib/pipeline/pretraining.py
    - atomlib/pipeline/sb3_peer.py
    - atomlib/pipeline/seeds.py
    - atomlib/policies.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/torch_state.py
    - atomlib/traces.py
    - atomlib/vision.py
    params:
    - base
    - pretrain
    outs:
    - reports/03_pretrain.ipynb:
        cache: false
    - data/pretrain
    - figures/fig_pretrain_unseen_tips.png
    - figures/fig_pretrain_unseen_tips.pdf
    metrics:
    - metrics/pretrain.json:
        cache: false
  baseline:
    cmd: python -m atomlib.stage baseline
    deps:
    - notebooks/04_baseline.ipynb
    - data/train
    - atomlib/__init__.py
    - atomlib/agent/__init__.py
    - atomlib/agent/checkpoint.py
    - atomlib/agent/curves.py
    - atomlib/agent/frame.py
    - atomlib/agent/networks.py
    - atomlib/agent/reexplore.py
    - atomlib/agent/replay.py
    - atomlib/agent/sac.py
    - atomlib/agent/train.py
    - atomlib/analysis.py
    - atomlib/classifier.py
    - atomlib/classifier_context.py
    - atomlib/classifier_data.py
    - atomlib/context_data.py
    - atomlib/data/__init__.py
    - atomlib/data/safeload.py
    - atomlib/data/schema.py
    - atomlib/data/store.py
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/baseline.py
    - atomlib/figures/style.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/outputs.py
    - atomlib/pipeline/training.py
    - atomlib/policies.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/torch_state.py
    - atomlib/traces.py
    - atomlib/vision.py
    params:
    - base
    - baseline
    outs:
    - reports/04_baseline.ipynb:
        cache: false
    - data/baseline
    - figures/fig2de_baseline_vs_rl.png
    - figures/fig2de_baseline_vs_rl.pdf
    - figures/fig2f_baseline_tip_path.png
    - figures/fig2f_baseline_tip_path.pdf
    metrics:
    - metrics/baseline.json:
        cache: false
  sites:
    cmd: python -m atomlib.stage sites
    deps:
    - notebooks/05_sites.ipynb
    - data/ingest
    - data/train
    - atomlib/__init__.py
    - atomlib/classifier_data.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/scan_image.py
    - atomlib/figures/sites.py
    - atomlib/figures/style.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/ingest.py
    - atomlib/pipeline/outputs.py
    - atomlib/pipeline/sites.py
    - atomlib/planning/__init__.py
    - atomlib/planning/registry.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/traces.py
    - atomlib/vision.py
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
    cmd: python -m atomlib.stage kagome
    deps:
    - notebooks/06_kagome.ipynb
    - data/pretrain
    - atomlib/__init__.py
    - atomlib/agent/__init__.py
    - atomlib/agent/checkpoint.py
    - atomlib/agent/context.py
    - atomlib/agent/curves.py
    - atomlib/agent/excitation.py
    - atomlib/agent/frame.py
    - atomlib/agent/networks.py
    - atomlib/agent/online_landing.py
    - atomlib/agent/pretrain.py
    - atomlib/agent/reexplore.py
    - atomlib/agent/replay.py
    - atomlib/agent/sac.py
    - atomlib/agent/train.py
    - atomlib/classifier.py
    - atomlib/classifier_context.py
    - atomlib/classifier_data.py
    - atomlib/context_data.py
    - atomlib/data/__init__.py
    - atomlib/data/safeload.py
    - atomlib/data/schema.py
    - atomlib/data/store.py
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/figures/__init__.py
    - atomlib/figures/build.py
    - atomlib/figures/scan_image.py
    - atomlib/figures/style.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/kagome.py
    - atomlib/pipeline/seeds.py
    - atomlib/planning
    - atomlib/policies.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/torch_state.py
    - atomlib/traces.py
    - atomlib/vision.py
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
    cmd: python -m atomlib.stage supplement
    deps:
    - notebooks/07_supplement.ipynb
    - data/ingest
    - atomlib/__init__.py
    - atomlib/agent/__init__.py
    - atomlib/agent/checkpoint.py
    - atomlib/agent/curves.py
    - atomlib/agent/frame.py
    - atomlib/agent/networks.py
    - atomlib/agent/reexplore.py
    - atomlib/agent/replay.py
    - atomlib/agent/sac.py
    - atomlib/agent/train.py
    - atomlib/analysis.py
    - atomlib/classifier.py
    - atomlib/classifier_context.py
    - atomlib/classifier_data.py
    - atomlib/context_data.py
    - atomlib/data
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/fidelity.py
    - atomlib/figures/__init__.py
    - atomlib/figures/fidelity.py
    - atomlib/figures/scan_image.py
    - atomlib/figures/style.py
    - atomlib/figures/supplement.py
    - atomlib/figures/training.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/pipeline/__init__.py
    - atomlib/pipeline/ingest.py
    - atomlib/pipeline/outputs.py
    - atomlib/pipeline/supplement.py
    - atomlib/pipeline/training.py
    - atomlib/policies.py
    - atomlib/render.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/torch_state.py
    - atomlib/traces.py
    - atomlib/vision.py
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
    - figures/fidelity_sim_vs_published.png
    - figures/fidelity_sim_vs_published.pdf
    metrics:
    - metrics/supplement.json:
        cache: false
    - metrics/fidelity.json:
        cache: false
  report:
    cmd: python -m atomlib.stage report
    deps:
    - notebooks/08_report.ipynb
    - metrics/ingest.json
    - metrics/classifier.json
    - metrics/train.json
    - metrics/pretrain.json
    - metrics/baseline.json
    - metrics/sites.json
    - metrics/kagome.json
    - metrics/supplement.json
    - metrics/fidelity.json
    - plots/train_curve.csv
    - atomlib/__init__.py
    - atomlib/analysis.py
    - atomlib/data/__init__.py
    - atomlib/data/safeload.py
    - atomlib/data/schema.py
    - atomlib/data/store.py
    - atomlib/env.py
    - atomlib/events.py
    - atomlib/instrument.py
    - atomlib/landing.py
    - atomlib/lattice.py
    - atomlib/params.py
    - atomlib/render.py
    - atomlib/report.py
    - atomlib/rewards.py
    - atomlib/scan_policy.py
    - atomlib/sim/__init__.py
    - atomlib/sim/microscope.py
    - atomlib/sim/physics.py
    - atomlib/sim/presets.py
    - atomlib/sim/scan.py
    - atomlib/sim/trace.py
    - atomlib/stage.py
    - atomlib/subpixel.py
    - atomlib/traces.py
    - atomlib/vision.py
    params:
    - base
    - report
    outs:
    - reports/08_report.ipynb:
        cache: false
    - reports/reproduction.md:
        cache: false
    - reports/reproduction.html:
        cache: false
    metrics:
    - metrics/report.json:
        cache: false
