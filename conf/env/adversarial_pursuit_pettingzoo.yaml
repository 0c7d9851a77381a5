# Adversarial Pursuit through TorchRL's stock PettingZooWrapper instead of the native batched backend:
# the same env, groups, keys and results for the same seed and actions (tests/test_envs.py), about 50x
# slower (make bench). For checking the PettingZoo path on an env with a native twin.
defaults:
  - adversarial_pursuit
  - _self_
backend: pettingzoo
stagger: false               # the PettingZoo backend runs its worlds in lockstep
