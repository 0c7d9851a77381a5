# @package _global_
# The README's main job: the paper's map (45), ppo_fast (how long: docs/speed.md, "How long things take").
total_env_steps: 60000
