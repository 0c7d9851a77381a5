# @package _global_
# The paper's comparison scaled to about 40 minutes on 2 CPU cores: map 45, ppo_fast, 3 seeds, 50k env
# steps per run, the snapshot playing as teammates (the other roles do not fit this budget).
# python -m marl_sp.train -m experiment=cpu_repro   (or: make reproduce)
env:
  map_size: 45
total_env_steps: 50000
checkpoint_every: 10
progress: false
hydra:
  sweeper:
    params:
      selfplay: none,naive,max_reward
      seed: 0,1,2
