# Threshold gate (as RLlib's self-play examples add a snapshot past a win-rate threshold): the current policy
# enters only when its reward beats the newest member's by `margin`; when full the oldest leaves.
defaults:
  - /RewardMarginGate_schema@_here_
  - _self_
_target_: marl_sp.selfplay.RewardMarginGate
margin: 0.0
