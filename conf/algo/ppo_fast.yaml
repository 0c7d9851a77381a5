# Settings chosen to learn the most per env step of the knobs docs/speed.md's time-to-hunt study tried: larger minibatches, few epochs.
defaults:
  - /PPOSettings_schema@_here_
  - _self_
_target_: marl_sp.ppo.PPOSettings
name: ppo_fast
frames_per_batch: 1000      # env steps per iteration (x75 agent transitions on map 45)
rollout_fragment: 125       # steps per world per iteration: 8 worlds
num_worlds: null            # null: one fragment per world per iteration
num_epochs: 4
minibatch_size: 2048        # agent transitions; 4096 took 1.6x the env steps to 1,000 hits (docs/speed.md)
lr: 1.0e-3
gamma: 0.99
lmbda: 0.95
clip_epsilon: 0.2
entropy_coeff: 0.05         # lower values let the predators collapse into never attacking (docs/findings.md)
critic_coeff: 1.0
loss_critic_type: l2
value_clip: null
max_grad_norm: 0.5
normalize_advantage: false  # raw GAE advantages: standardised ones let the penalty of -0.2 per attack
                            # outweigh the entropy bonus, and the predators stop attacking (measured)
kl_coeff: 0.0
kl_target: 0.01
time_limit: bootstrap       # or terminal: an episode cut by the time limit ends its return there
