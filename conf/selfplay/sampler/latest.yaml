# Always the newest member.
defaults:
  - /LatestSampler_schema@_here_
  - _self_
_target_: marl_sp.selfplay.LatestSampler
