# @package _global_
# Seconds-long runs for tests and for trying a sweep: map 20 (5 predators, 10 prey), tiny networks.
# For MAgent2 envs (map_size is theirs): with an MPE env the start-up checks refuse it, naming this preset.
env:
  map_size: 20
  max_cycles: 100
algo:
  frames_per_batch: 200
  rollout_fragment: 50
  minibatch_size: 512
  num_epochs: 2
model:
  hidden: [64, 64]
selfplay:
  size: 3
total_env_steps: 1000
checkpoint_every: 2
progress: false
