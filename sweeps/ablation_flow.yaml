# Flow-matching vs Gaussian low-level policy for HiQC on the 9 tasks (the paper's flow ablation):
# 9 tasks x 2 policies x 4 seeds = 72 trials, variants policy=flow and policy=gaussian.
name: ablation_flow
methods: [hiqc]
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
grid:
  policy: [flow, gaussian]
training:
  steps: 1000000
  eval_every: 100000
  eval_episodes: 50
resources:
  cpu: 2
  gpu: 0.25
max_failures: 3
