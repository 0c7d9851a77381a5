# MAgent2 combined_arms (native batched backend). Keywords below pass through to combined_arms's parallel_env.
_target_: marl_sp.envs.make_env
name: combined_arms
backend: magent
stagger: true               # desynchronised worlds: every batch holds every phase of the episode
seed: ${seed}
device: ${device}
return_state: false
map_size: 45
max_cycles: 1000
minimap_mode: false
extra_features: false
