# Every `resample_every` iterations the current policy's parameters are replaced by the sampled snapshot's
# and training continues from there (with max_reward: training keeps restarting from the best found).
defaults:
  - /Restart_schema@_here_
  - _self_
_target_: marl_sp.selfplay.Restart
name: restart
resample_every: 5
