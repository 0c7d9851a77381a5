# In a share of the worlds the whole group acts with the sampled snapshot and the other groups learn
# against it; the current policy learns only from the worlds where it plays.
defaults:
  - /Opponents_schema@_here_
  - _self_
_target_: marl_sp.selfplay.Opponents
name: opponents
frozen_share: 0.25
resample_every: 1
