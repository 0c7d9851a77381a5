# The paper's Table 1 with RLlib's PPO semantics, so results compare with the paper.
defaults:
  - /PPOSettings_schema@_here_
  - _self_
_target_: marl_sp.ppo.PPOSettings
name: ppo_rllib
frames_per_batch: 4000      # train_batch_size, in env steps: every agent's transition counts (300k on map 45)
rollout_fragment: 200       # sample_batch_size / rollout_fragment_length: GAE bootstraps every 200 steps
num_worlds: null            # null: one fragment per world (20 worlds). RLlib's layout: a few long-running
                            # worlds, each giving several fragments in a row (e.g. 2: 2,000 steps each)
num_epochs: 30              # num_sgd_iter
minibatch_size: 128         # sgd_minibatch_size, agent transitions
lr: 5.0e-5
gamma: 0.99
lmbda: 1.0
clip_epsilon: 0.3           # clip_param
entropy_coeff: 0.0
critic_coeff: 1.0           # vf_loss_coeff
loss_critic_type: l2
value_clip: 10.0            # vf_clip_param, PPO2-style around the old value
max_grad_norm: null         # grad_clip: None
normalize_advantage: true   # standardised once per policy batch
kl_coeff: 0.2               # adaptive KL penalty on top of clipping
kl_target: 0.01
time_limit: bootstrap       # the critic values the state the time limit cut; RLlib of the paper's era
                            # treated the limit as terminal (algo.time_limit=terminal)
