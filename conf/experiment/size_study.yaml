# @package _global_
# The menagerie-size study (issue 22; the paper's first open question): max-reward self-play at menagerie
# sizes 1, 3, 10 and 30, 5 seeds each, with everything else the main study's (experiment=cpu_repro: map 45,
# ppo_fast, 100k env steps per run, the teammates role, a candidate per 4,000 env steps scored by 16
# evaluation episodes). 20 runs, two at a time; how long (estimated): docs/speed.md, "How long things take".
# python -m marl_sp.train -m experiment=size_study   (or: make size-study; run again after a kill to resume)
defaults:
  - cpu_repro
hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4   # first: a sweep cut short still has every size of its first seeds
      selfplay: max_reward
      selfplay.size: 1,3,10,30
