# simple_tag with continuous actions: each agent's action is a Box(0, 1) of 5 (no-op and the four
# pushes), so the policy is a TanhNormal squashed into [0, 1] (marl_sp.ppo.make_actor).
defaults:
  - simple_tag
  - _self_
continuous_actions: true
