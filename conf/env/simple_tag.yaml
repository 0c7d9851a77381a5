# MPE simple_tag (mpe2) through TorchRL's PettingZoo wrapper: 3 slower adversaries chase 1 faster agent
# among 2 obstacles; 25-step episodes. Brings its PPO preset (algo=ppo_mpe); algo=... on the command line wins.
defaults:
  - override /algo@_global_.algo: ppo_mpe
_target_: marl_sp.envs.make_env
name: simple_tag
backend: pettingzoo
seed: ${seed}
device: ${device}
num_good: 1
num_adversaries: 3
num_obstacles: 2
max_cycles: 25
continuous_actions: false
