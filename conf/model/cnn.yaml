# RLlib's filters for small views: 5x5 convolutions with stride 2 (10x10 -> 5x5 -> 3x3), then 256 units.
# About the MLP's cost per sample; model=cnn_padded keeps the whole 10x10 view through both layers.
_target_: marl_sp.models.CNN
channels: [16, 32]
kernel: 5
stride: 2
hidden: [256]
activation: relu
critic: local
critic_context: observations
