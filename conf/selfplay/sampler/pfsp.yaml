# AlphaStar's prioritized fictitious self-play: P(member) ~ f(x), x the current policy's estimated
# win (reward) share against it; f: hard (1-x)^2, variance x(1-x), linear 1-x.
defaults:
  - /PFSPSampler_schema@_here_
  - _self_
_target_: marl_sp.selfplay.PFSPSampler
weighting: hard
ema: 0.1
