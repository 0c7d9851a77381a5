# The current policy's mean episode reward per agent over the episodes that ended in the last `iterations`
# iterations: RLlib's 100 episodes at the paper's 8 episodes an iteration (12.5 iterations), counted in
# iterations so that the window holds the last few policies' play whatever the batch size.
defaults:
  - /WindowReward_schema@_here_
  - _self_
_target_: marl_sp.selfplay.WindowReward
iterations: 12
