# MPE simple_tag (mpe2 package) through TorchRL's PettingZoo wrapper: adversaries chase the agent.
_target_: marl_sp.envs.make_env
name: simple_tag
backend: pettingzoo
num_envs: 4
seed: ${seed}
device: ${device}
num_good: 1
num_adversaries: 3
num_obstacles: 2
max_cycles: 25
continuous_actions: false
