# HiQC's sensitivity to the action chunk size k on scene-play (the paper's Figure: performance rises
# from k = 1 to k = 5 and falls for larger k): 5 values x 4 seeds = 20 trials, tagged
# hiqc.axis.chunk_size. A chunk must not run past its subgoal, so k stops at scene's c = 10.
name: sensitivity_chunk
methods: [hiqc]
environments: [scene-play-v0]
seeds: [0, 1, 2, 3]
grid:
  chunk_size: [1, 2, 5, 8, 10]
training:
  steps: 1000000
  eval_every: 100000
  eval_episodes: 50
resources:
  cpu: 2
  gpu: 0.25
max_failures: 3
