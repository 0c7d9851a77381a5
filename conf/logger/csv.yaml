# metrics.csv in the run dir only (it is always written, whichever logger is chosen).
_target_: null
