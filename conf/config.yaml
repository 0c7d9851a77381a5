# python -m marl_sp.train [overrides]  — every group below is chosen by name, e.g. algo=ppo_rllib model=cnn
defaults:
  - config_schema               # the keys' types (marl_sp.schemas): Hydra refuses a wrong one
  - _self_
  - algo: ppo_fast
  - env: adversarial_pursuit   # after algo: an env config may choose its own algo preset
  - model: mlp
  - selfplay: none
  - logger: csv
  - experiment: default

seed: 0
device: cpu                 # cpu, cuda, cuda:1 ...
total_env_steps: 60000      # training budget in env steps (all worlds together)
train_groups: null          # groups that learn (null: all); the others act with their current policy
resume: null                # a run dir: continue its last checkpoint there
checkpoint_every: 5         # iterations between checkpoints (and one at the end)
progress: true              # the progress bar
torch_threads: null         # torch intra-op threads (null: torch's default)
parallel_updates: auto      # the groups' PPO updates side by side in forked processes (auto: on a CPU with
                            # 2+ torch threads at algo.minibatch_size <= 128, where it pays: docs/speed.md)
metrics_smoothing_episodes: 100  # episode statistics: moving mean over the last N episodes (RLlib's)
collector:
  num_workers: 1            # processes stepping the worlds (TorchRL's MultiSyncCollector when > 1)

hydra:
  # .hydra/ (the command's config, overrides, Hydra's own) is written by the run once it holds the run dir's
  # lock and the run dir accepts it (marl_sp.train.main), not by Hydra before: a refused writer changes nothing
  output_subdir: null
  job_logging:
    handlers:
      file:
        class: marl_sp.run.LogFileHandler  # never through a link or a hard link planted at <job>.log
        delay: true  # <job>.log only once something is logged: not by a writer refused at the lock
  callbacks:
    sweep_outcomes:  # a sweep: a signal stops every job cleanly; each job's outcome; exit 75 if one stopped
      _target_: marl_sp.sweep.SweepOutcomes
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${selfplay.name}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [progress, logger, logger.mode, hydra/launcher, hydra.launcher.n_jobs, torch_threads]
