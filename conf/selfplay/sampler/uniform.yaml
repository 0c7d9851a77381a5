# The paper's: every member equally likely.
defaults:
  - /UniformSampler_schema@_here_
  - _self_
_target_: marl_sp.selfplay.UniformSampler
