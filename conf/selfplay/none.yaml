# The paper's baseline: plain PPO with parameter sharing for every group, no self-play.
defaults:
  - reward: batch             # unread without groups: here so that an experiment may choose the gate's reward
                              # for every scheme of its sweep (experiment=cpu_repro: override /selfplay/reward)
name: none
groups: []
