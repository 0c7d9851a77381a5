# Parallel runs on this machine (joblib). Give each job a share of the cores: torch_threads=1 with n_jobs=2
# on 2 cores.
defaults:
  - joblib
n_jobs: 2
