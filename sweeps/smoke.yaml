# The README's first sweep: a few methods on a small, offline-generated pointmaze dataset with small
# networks, two seeds each. Under 10 minutes on a laptop's CPU (docs/results.md):
#   hiqc sweep run sweeps/smoke.yaml
# It prints where to browse the results (an MLflow server over the sweep's SQLite file).
name: smoke
methods: [gcbc, hiql, hiqc]
environments:
  - id: pointmaze-medium-navigate-v0
    source: generate
    episodes: 100
    episode_steps: 500
seeds: [0, 1]
overrides:
  hidden_dims: [64, 64]
  batch_size: 256
training:
  steps: 10000
  log_every: 1000
  eval_every: 5000
  eval_episodes: 5
  checkpoint_every: 5000
resources:
  cpu: 1
  gpu: 0
max_failures: 1
