# @package _global_
# The paper's own setting at CPU scale: Table 1's PPO with RLlib's semantics (ppo_rllib) on map 45 for
# 10 iterations (40k env steps), checkpointed every iteration so that it can run in parts (resume=).
# python -m marl_sp.train experiment=rllib_cpu [selfplay=max_reward]   (or: make rllib)
defaults:
  - override /algo: ppo_rllib
env:
  map_size: 45
  tag_penalty: -0.2
total_env_steps: 40000
checkpoint_every: 1
