# RLlib's policy_reward_mean: the group's mean episode reward per agent (current policy's agents only) over
# the last metrics_smoothing_episodes finished episodes. The paper's most plausible reading.
defaults:
  - /SmoothedReward_schema@_here_
  - _self_
_target_: marl_sp.selfplay.SmoothedReward
