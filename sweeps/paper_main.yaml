# The paper's main table (ALGORITHMS.md §4.4): 9 methods x 9 tasks x 4 seeds = 324 trials, each with the
# paper's hyperparameters from the registry (shared defaults and per-domain tables), 10^6 gradient
# steps, evaluated every 10^5 steps with 50 episodes per task. Dataset ids per ALGORITHMS.md §4.3, read
# from the OGBench cache (downloaded there when missing). Four trials share one GPU.
name: paper_main
methods: [gcbc, qc, hgcbc, hgcbcac, dqc, crl, gciql, hiql, hiqc]
environments:
  - antmaze-large-navigate-v0
  - antmaze-giant-navigate-v0
  - humanoidmaze-large-navigate-v0
  - humanoidmaze-giant-navigate-v0
  - pointmaze-large-navigate-v0
  - pointmaze-giant-navigate-v0
  - cube-triple-play-v0
  - puzzle-4x6-play-v0
  - scene-play-v0
seeds: [0, 1, 2, 3]
training:
  steps: 1000000
  eval_every: 100000
  eval_episodes: 50
resources:
  cpu: 2
  gpu: 0.25
max_failures: 3
