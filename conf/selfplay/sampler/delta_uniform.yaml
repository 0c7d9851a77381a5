# Bansal et al.: uniform over the newest (1 - delta) share of the menagerie.
_target_: marl_sp.selfplay.DeltaUniformSampler
delta: 0.5
