# MPE simple_spread (mpe2) through TorchRL's PettingZoo wrapper: 3 cooperating agents cover 3 landmarks
# without colliding; 25-step episodes. Brings its PPO preset (algo=ppo_mpe_spread: ppo_mpe at lr 3e-4); algo=...
# on the command line wins.
defaults:
  - override /algo@_global_.algo: ppo_mpe_spread
_target_: marl_sp.envs.make_env
name: simple_spread
backend: pettingzoo
seed: ${seed}
device: ${device}
N: 3
local_ratio: 0.5
max_cycles: 25
continuous_actions: false
