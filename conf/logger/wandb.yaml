# wandb as well as metrics.csv. Offline unless mode=online; it never blocks on a missing network.
_target_: marl_sp.loggers.WandbLogger
project: marl_sp
entity: null
mode: offline
group: ${env.name}-${selfplay.name}-size${oc.select:selfplay.size,0}   # one group per scheme and size
job_type: ${algo.name}
name: ${selfplay.name}-size${oc.select:selfplay.size,0}-s${seed}  # one run per seed
tags: [ "${env.name}", "${algo.name}", "${selfplay.name}" ]
init_timeout: 30
