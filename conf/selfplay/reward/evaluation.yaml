# Seeded episodes of the candidate (the whole group) against the other groups' current policies, without
# learning; the same seeds for every candidate. Costs episodes x max_cycles env steps per decision: set
# selfplay.gate_every to gate less often.
defaults:
  - /EvaluationReward_schema@_here_
  - _self_
_target_: marl_sp.selfplay.EvaluationReward
episodes: 8                 # whole episodes per decision
worlds: 4                   # worlds played at once
seed: 1234
