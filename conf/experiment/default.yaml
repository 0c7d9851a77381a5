# @package _global_
# The README's main job: the paper's map (45), ppo_fast, about five minutes on 2 cores.
total_env_steps: 60000
