# The paper's naive self-play: menagerie of 10, newest in / oldest out, uniform sampling. Predators only.
defaults:
  - gate: fifo
  - sampler: uniform
  - role: teammates
  - reward: smoothed          # what the gate reads: batch, smoothed (RLlib's policy_reward_mean), evaluation
name: naive
groups: [predator]
size: 10
reward_window: 1            # iterations of the candidate's own reward averaged for the gate
gate_every: 1               # iterations between the gate's decisions
keep_candidates: false      # keep every gated candidate's match in the run dir (candidates/)
