# MPE simple_adversary (mpe2) through TorchRL's PettingZoo wrapper: 2 good agents, one knowing the target
# landmark, against 1 adversary that does not; 25-step episodes. Brings its PPO preset (algo=ppo_mpe).
defaults:
  - override /algo@_global_.algo: ppo_mpe
_target_: marl_sp.envs.make_env
name: simple_adversary
backend: pettingzoo
seed: ${seed}
device: ${device}
N: 2
max_cycles: 25
continuous_actions: false
