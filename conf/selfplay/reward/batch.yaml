# The gate reads the candidate's own batch: its agents' mean episode return per agent in the batch it
# collected (averaged over selfplay.reward_window batches). One batch is about two episodes' worth: noisy.
defaults:
  - /BatchReward_schema@_here_
  - _self_
_target_: marl_sp.selfplay.BatchReward
