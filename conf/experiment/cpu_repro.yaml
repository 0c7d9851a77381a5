# @package _global_
# The paper's comparison at CPU scale (docs/results): map 45, ppo_fast, 10 seeds x 3 schemes, 100k env steps
# per run, self-play on the predators with the snapshot playing as teammates (the role pilot's choice,
# docs/results/README.md). The budget: the baseline's per-iteration hits plateau from about 30k env steps
# (docs/speed.md, "The study's schedule": 1,300-2,500 from 28k to 50k in seeds 0-1), the role pilot's
# smoothed ones level off from 75k; and 100k keeps `make reproduce` within 5 hours on the 2-core machine with
# the gate's evaluation episodes (120k: about 5.0 h, 140k: 5.6 h, estimated). Two runs at a time, one core
# each; how long that takes (estimated): docs/speed.md, "How long things take".
# python -m marl_sp.train -m experiment=cpu_repro   (or: make reproduce; run again after a kill to resume)
defaults:
  - override /hydra/launcher: local
  - override /selfplay/reward: evaluation
env:
  map_size: 45
total_env_steps: 100000
# The paper's schedule: one candidate per 4,000 env steps (4 iterations of ppo_fast's 1,000), so that a
# menagerie of 10 spans 40,000 env steps; iterations of 4,000 env steps took twice the env steps to hunt
# (docs/speed.md, "The study's schedule"). The gate scores each candidate by 16 seeded evaluation episodes:
# benchmarks/bench_gate_accuracy.py found the 100-episode window (50 iterations here) judging the last 50
# iterations' trend rather than the candidate, and 16 episodes the most accurate per env step (README).
# Equal learning: with 5 of the 25 predators frozen, the current policy acts in 20 agents' worth of steps.
# Two extra worlds (10 in all) give it the baseline's 25,000 transitions and SGD steps an iteration; the prey
# learn from the first 8 worlds only. The extra worlds' 250 env steps an iteration are self-play's overhead
# (extra_env_steps), like the gate's evaluation episodes.
# Every gated candidate is kept, with the prey it was evaluated against (1.55 MB each, 54 MB a self-play run;
# docs/selfplay.md), for `python -m marl_sp.evaluate candidates`: the gate's scores against an independent
# evaluation (make reproduce runs it for the max-reward runs: 100,000 env steps a run, about 95 s on one core).
selfplay:
  equal_learning: true
  gate_every: 4
  keep_candidates: true
  reward:
    episodes: 16
    worlds: 16                # all 16 at once: 15% less time a decision than 8 worlds of 2 (measured)
checkpoint_every: 10
progress: false
torch_threads: 1
hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4,5,6,7,8,9   # seeds first: a sweep cut short still has every scheme of its first seeds
      selfplay: none,naive,max_reward
