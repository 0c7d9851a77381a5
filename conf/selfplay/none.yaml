# The paper's baseline: plain PPO with parameter sharing for every group, no self-play.
name: none
groups: []
