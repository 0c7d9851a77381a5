# The paper's gate: once full, the current policy enters only if its mean reward beats the lowest member's,
# which then leaves.
defaults:
  - /MaxRewardGate_schema@_here_
  - _self_
_target_: marl_sp.selfplay.MaxRewardGate
