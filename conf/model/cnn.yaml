# Two 3x3 conv layers over the (H, W, C) view, then one 256-unit layer.
_target_: marl_sp.models.CNN
channels: [32, 32]
kernel: 3
hidden: [256]
activation: relu
critic: local
critic_context: observations
