# MAgent2 gather (fixed 200x200 map, 495 omnivores), native batched backend.
_target_: marl_sp.envs.make_env
name: gather
backend: magent
stagger: true               # desynchronised worlds: every batch holds every phase of the episode
seed: ${seed}
device: ${device}
return_state: false
max_cycles: 500
minimap_mode: false
extra_features: false
