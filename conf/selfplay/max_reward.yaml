# The paper's max-reward self-play: menagerie of 10, the current policy enters only if its mean reward beats
# the lowest member's (then evicted), uniform sampling. Predators only; the prey keep plain PPO.
defaults:
  - /SelfPlaySettings_schema@_here_
  - gate: max_reward
  - sampler: uniform
  - role: teammates
  - reward: smoothed          # what the gate reads: batch, smoothed (RLlib's policy_reward_mean), evaluation
  - _self_
name: max_reward
groups: [predator]
size: 10
reward_window: 1
gate_every: 1               # iterations between the gate's decisions
equal_learning: false       # true: extra worlds give the group the baseline's transitions and SGD steps
keep_candidates: false      # keep every gated candidate's match in the run dir (candidates/)
