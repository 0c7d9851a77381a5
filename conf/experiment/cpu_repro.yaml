# @package _global_
# The paper's comparison at CPU scale (docs/results): map 45, ppo_fast, 5 seeds x 3 schemes, 140k env steps
# per run, self-play on the predators with the snapshot playing as teammates (the role pilot's choice,
# docs/results/README.md). The budget is the role pilot's measured curve: the baseline's hits level off from
# about 75k env steps and peak near 110k; max-reward's gate rejects its first candidate near 77k. Two runs at
# a time, one core each (about 140 env steps/s per run on 2 cores): about 2.3 hours.
# python -m marl_sp.train -m experiment=cpu_repro   (or: make reproduce; run again after a kill to resume)
defaults:
  - override /hydra/launcher: local
env:
  map_size: 45
total_env_steps: 140000
checkpoint_every: 10
progress: false
torch_threads: 1
hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4             # seeds first: a sweep cut short still has every scheme of its first seeds
      selfplay: none,naive,max_reward
