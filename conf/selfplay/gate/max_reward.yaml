# The paper's gate: once full, the current policy enters only if its mean reward beats the lowest member's,
# which then leaves.
_target_: marl_sp.selfplay.MaxRewardGate
