# One section per pipeline stage (same name as the stage and its notebook) plus `base`.
# `base.budget: ci` shrinks every stage to a smoke-size run (CI: `dvc exp run --temp -S base.budget=ci`); the episode
# and trace counts below are the full (paper-scale) run, multiplied by `base.ci_scale` under the CI budget.
base:
  seed: 0
  budget: full
  ci_scale: 0.05

ingest:
  # The paper's published dataset (training_data/NNNNN.npy): used when this folder holds it, else the simulator.
  published_path: data/raw
  n_traces: 10000          # simulated "earlier experiment" traces for pretraining the classifier
  tips: tip1,tip2,tip3

classifier:
  epochs: 8
  test_fraction: 0.1
  channels: 8
  seeds: 3                 # pretraining seeds (held-out split and initialisation): the report's spread

train:
  # Continued training through the paper's tip changes (Fig. 2a,b): episode:tip at which each tip starts.
  tip_schedule: "0:tip1,1000:tip2,1600:tip3"
  episodes: 2400
  scan_policy: classifier  # classifier: the paper's scan rule; always: scan after every manipulation
  # The paper's 20-40 %: with the formula at c = 2 the rule scans after 0.83 / 0.87 / 0.89 of this stage's
  # manipulations at 0.2 / 0.3 / 0.4 (the paper: ~90 %; benchmarks/bench_scan_fraction.py). The random scans
  # are what catches the moves the CNN and the formula miss (most of tip3's).
  random_scan_prob: 0.4
  seeds: 3                 # seed, seed + 1, …: the first draws the figures, all feed the report's spreads

pretrain:
  # One agent pretrained across the tip prior (prior:0, prior:1, ... a new one every tip_every episodes, hazards on,
  # a context of its last `context` manipulations), then met on tips it never saw.
  # Budget (make repro stays under 45 min on 2 cores; this stage <= ~12 min): measured on this (loaded) machine as
  # CPU seconds, an idle core's wall time: pretraining 3000 episodes 133 s (0.044 s each), each evaluation tip 18 s
  # (SB3 9.0, fine-tuning and from scratch 3.6 each, the tuned search 1.7, zero-shot 0.3), the whole stage 566 s
  # (9.4 min, kernel included) with 20 unseen tips + tip1-3 and one seed. Three seeds, each meeting 10 unseen tips of
  # its own + tip1-3 (30 unseen tips in all; the agents from scratch, atomlib's and SB3's, on the first seed's only,
  # where they take 2/3 of a tip's time): ~6 + 2 x 3.6 min. Pretraining is shortened from the CLI's 6000 episodes
  # to fit (each 1000 more: ~45 s a seed).
  episodes: 3000
  tip_every: 20
  context: 8
  unseen_from: 1000        # prior:1000, ... : pretraining meets prior:0 ... prior:(episodes / tip_every - 1) only
  unseen_tips: 10          # per seed: seed k meets prior:(unseen_from + 10 k) ... (the spread holds the tips' draw)
  tips: tip1,tip2,tip3     # the presets, met as the unseen prior tips
  finetune_episodes: 50    # online episodes of the fine-tuned, from-scratch and SB3 agents on each tip
  eval_episodes: 100       # deterministic evaluation episodes per policy, tip and point of the curves
  tune_episodes: 50        # episodes per candidate of the tuned policy's search
  seeds: 3                 # pretraining seeds (seed, seed + 1, ...): each pretrains and meets its tips; 1 under ci

baseline:
  tips: tip1,tip2,tip3
  episodes: 2000
  seeds: 3
  tune_episodes: 300
  rl_episodes: 1000        # evaluation episodes of each continued-RL agent (Fig. 2d,e)

sites:
  window_nm: 0.6
  bandwidth_nm: 0.02

kagome:
  design: kagome42
  # pretrain: the pretrained agent's run folder (zero-shot on agent_tip, its bias capped by the excitation guard:
  # tip2's 11 mV threshold cost the train stage's agent 16 of its 21 misses a build); train: the train stage's
  # agent saved at the end of agent_tip's stretch
  agent: pretrain
  agent_tip: tip2          # the tip the builds run on (and, for agent: train, whose stretch's agent builds)
  seeds: 3                 # builds from seed, seed + 1, … (each its own deposition); 1 under the CI budget
  # Instrument time, minutes. The paper: "One manipulation together with the required STM scan takes roughly one
  # minute" (no split given); the split is ours: the tip's path takes seconds, the scan most of the minute. A
  # build's survey frames count as one scan each.
  manipulation_min: 0.1
  scan_min: 0.9

supplement:
  co_episodes: 2000        # Co/Ag(111), each regime (Fig. S1, S2; the paper: ~2000 close, 1000 high-bias)
  alt_episodes: 2000       # agents trained with the alternative reward and with Eq. 1 (Fig. S10; the paper: 2000)
  seeds: 3                 # seeds of each supplement run (mean and 95 % interval); 1 under the CI budget
  alt_weight: 1.0
  alt_tip: tip1
  # The simulator beside the published dataset (when the ingest stage found it; else metrics/fidelity.json says
  # skipped): its manipulations replayed on these simulated tips, at most fidelity_traces of them (x ci_scale under
  # the CI budget), and the paper's CNN trained fidelity_epochs passes on each set, tested on both.
  fidelity_tips: tip1,tip2,tip3
  fidelity_traces: 2000
  fidelity_epochs: 4

report:
  # The fresh run's metrics are compared with those committed at this git revision (what moved is listed).
  committed_ref: HEAD
