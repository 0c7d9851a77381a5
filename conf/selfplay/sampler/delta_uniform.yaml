# Bansal et al.: uniform over the newest (1 - delta) share of the menagerie.
defaults:
  - /DeltaUniformSampler_schema@_here_
  - _self_
_target_: marl_sp.selfplay.DeltaUniformSampler
delta: 0.5
