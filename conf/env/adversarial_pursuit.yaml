# MAgent2 adversarial_pursuit (native batched backend). Keywords below pass through to adversarial_pursuit's parallel_env.
_target_: marl_sp.envs.make_env
name: adversarial_pursuit
backend: magent
stagger: true               # desynchronised worlds: every batch holds every phase of the episode
seed: ${seed}
device: ${device}
return_state: false
map_size: 45
max_cycles: 500
minimap_mode: false
extra_features: false
tag_penalty: -0.2
