# For the MPE envs (25-step episodes, 2-6 agents): fragments of two episodes from 20 worlds, minibatches
# that fit the smallest group (one agent: 1,000 transitions per iteration), standardised advantages.
defaults:
  - /PPOSettings_schema@_here_
  - _self_
_target_: marl_sp.ppo.PPOSettings
name: ppo_mpe
frames_per_batch: 1000      # env steps per iteration
rollout_fragment: 50        # two 25-step episodes per world: 20 worlds
num_worlds: null            # null: one fragment per world per iteration
num_epochs: 4
minibatch_size: 500         # agent transitions; <= the one-agent group's 1,000 per iteration
lr: 1.0e-3
gamma: 0.99
lmbda: 0.95
clip_epsilon: 0.2
entropy_coeff: 0.01
critic_coeff: 1.0
loss_critic_type: l2
value_clip: null
max_grad_norm: 0.5
normalize_advantage: true
kl_coeff: 0.0
kl_target: 0.01
time_limit: bootstrap       # or terminal: an episode cut by the time limit ends its return there
