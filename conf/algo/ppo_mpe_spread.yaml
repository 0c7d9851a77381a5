# ppo_mpe at a third of its learning rate, for simple_spread (discrete and continuous): at lr 1e-3 its
# three cooperating agents end 60k env steps worse than random ones in 5 seeds of 5, at 3e-4 better in 4
# (docs/environments.md, "Env configs").
defaults:
  - ppo_mpe
  - _self_
name: ppo_mpe_spread
lr: 3.0e-4
