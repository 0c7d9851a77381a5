# The paper's naive gate: every iteration the current policy enters; when full the oldest leaves.
defaults:
  - /FIFOGate_schema@_here_
  - _self_
_target_: marl_sp.selfplay.FIFOGate
