# ML-Agents' play_against_latest_model_ratio: with probability p the current policy, else a uniform member.
defaults:
  - /LatestRatioSampler_schema@_here_
  - _self_
_target_: marl_sp.selfplay.LatestRatioSampler
p: 0.5
