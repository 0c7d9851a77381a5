# wandb as well as metrics.csv. Offline unless mode=online; it never blocks on a missing network.
_target_: marl_sp.loggers.WandbLogger
project: marl_sp
entity: null
mode: offline
# One group per setting compared on a dashboard: env, map, algo, scheme, role and menagerie size.
group: ${env.name}-map${oc.select:env.map_size,none}-${algo.name}-${selfplay.name}-${oc.select:selfplay.role.name,none}-size${oc.select:selfplay.size,0}
job_type: ${algo.name}
name: ${selfplay.name}-size${oc.select:selfplay.size,0}-s${seed}  # one run per seed
tags: [ "${env.name}", "${algo.name}", "${selfplay.name}" ]
init_timeout: 30
