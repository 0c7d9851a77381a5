# MAgent2 battlefield (native batched backend). Keywords below pass through to battlefield's parallel_env.
_target_: marl_sp.envs.make_env
name: battlefield
backend: magent
stagger: true               # desynchronised worlds: every batch holds every phase of the episode
seed: ${seed}
device: ${device}
return_state: false
map_size: 80
max_cycles: 1000
minimap_mode: false
extra_features: false
