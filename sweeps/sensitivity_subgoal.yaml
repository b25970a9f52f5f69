# HiQC's sensitivity to the subgoal interval c on scene-play (the paper reports an interior optimum;
# the registry's scene value is c = 10): 5 values x 4 seeds = 20 trials, tagged hiqc.axis.subgoal_steps.
name: sensitivity_subgoal
methods: [hiqc]
environments: [scene-play-v0]
seeds: [0, 1, 2, 3]
grid:
  subgoal_steps: [5, 10, 25, 50, 100]
training:
  steps: 1000000
  eval_every: 100000
  eval_episodes: 50
resources:
  cpu: 2
  gpu: 0.25
max_failures: 3
