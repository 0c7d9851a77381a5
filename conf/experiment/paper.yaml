# @package _global_
# The paper's experiment: map 45 (25 predators, 50 prey), Table 1 PPO with RLlib's semantics, the three
# schemes, 10 seeds. python -m marl_sp.train -m experiment=paper [hydra/launcher=slurm]
# A cluster job: how long one run takes on 2 CPU cores is in docs/speed.md, "How long things take".
defaults:
  - override /algo: ppo_rllib
env:
  map_size: 45
  tag_penalty: -0.2
total_env_steps: 2000000    # 500 iterations of 4,000 env steps (the paper does not state its length)
checkpoint_every: 10
hydra:
  sweeper:
    params:
      selfplay: none,naive,max_reward
      seed: range(10)
