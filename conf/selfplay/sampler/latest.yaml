# Always the newest member.
_target_: marl_sp.selfplay.LatestSampler
