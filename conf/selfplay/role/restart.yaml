# Every `resample_every` iterations the current policy's parameters are replaced by the sampled snapshot's
# and training continues from there (with max_reward: training keeps restarting from the best found).
_target_: marl_sp.selfplay.Role
name: restart
frozen_share: 0.0
resample_every: 5
