# The paper's naive self-play: menagerie of 10, newest in / oldest out, uniform sampling. Predators only.
defaults:
  - /SelfPlaySettings_schema@_here_
  - gate: fifo
  - sampler: uniform
  - role: teammates
  - reward: smoothed          # what the gate reads: batch, smoothed (RLlib's policy_reward_mean), evaluation
  - _self_
name: naive
groups: [predator]
size: 10
reward_window: 1            # iterations of the candidate's own reward averaged for the gate
gate_every: 1               # iterations between the gate's decisions
equal_learning: false       # true: extra worlds give the group the baseline's transitions and SGD steps
keep_candidates: false      # keep every gated candidate's match in the run dir (candidates/)
