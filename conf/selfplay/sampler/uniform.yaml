# The paper's: every member equally likely.
_target_: marl_sp.selfplay.UniformSampler
