# @package _global_
# Which reading of Algorithm 1 (docs/results/README.md): one seed of max-reward self-play per role
# (teammates, restart, opponents) next to the baseline, on map 45 at the study's long budget; two runs at a
# time, one core each. make pilot
env:
  map_size: 45
total_env_steps: 200000
checkpoint_every: 10
progress: false
torch_threads: 1
