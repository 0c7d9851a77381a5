# A share of the group's agents in every world act with the sampled snapshot (frozen); only the current
# policy's agents' transitions train it.
defaults:
  - /Teammates_schema@_here_
  - _self_
_target_: marl_sp.selfplay.Teammates
name: teammates
frozen_share: 0.2
resample_every: 1
