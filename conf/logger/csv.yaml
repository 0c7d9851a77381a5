# metrics.csv in the run dir only (it is always written).
name: csv
