# MAgent2 tiger_deer (native batched backend). Keywords below pass through to tiger_deer's parallel_env.
_target_: marl_sp.envs.make_env
name: tiger_deer
backend: magent
stagger: true               # desynchronised worlds: every batch holds every phase of the episode
seed: ${seed}
device: ${device}
return_state: false
map_size: 45
max_cycles: 300
minimap_mode: false
extra_features: false
