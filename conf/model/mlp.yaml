# Flattened observations through 2x256 tanh layers (RLlib's fcnet); actor and critic separate.
defaults:
  - /MLP_schema@_here_
  - _self_
_target_: marl_sp.models.MLP
hidden: [256, 256]
activation: tanh
critic: local               # local | centralised (MAPPO, within the group)
critic_context: observations  # centralised critic sees the group's observations, or the env's global state
