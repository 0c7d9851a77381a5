# The paper's naive gate: every iteration the current policy enters; when full the oldest leaves.
_target_: marl_sp.selfplay.FIFOGate
