# A random-policy rollout of an env: its episode statistics and throughput.
# python -m marl_sp.rollout env=battle env.map_size=30 steps=2000
defaults:
  - algo: ppo_fast            # unused here; env configs may choose their algo preset (conf/env/simple_*.yaml)
  - env: adversarial_pursuit
  - _self_

seed: 0
device: cpu
num_envs: 8          # worlds stepped together
steps: 2000          # env steps per world
