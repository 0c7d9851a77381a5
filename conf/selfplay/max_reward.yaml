# The paper's max-reward self-play: menagerie of 10, the current policy enters only if its mean reward beats
# the lowest member's (then evicted), uniform sampling. Predators only; the prey keep plain PPO.
defaults:
  - gate: max_reward
  - sampler: uniform
  - role: teammates
name: max_reward
groups: [predator]
size: 10
reward_window: 1
