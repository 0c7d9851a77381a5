# Strided convolutions in the spirit of RLlib's filters for small views: 16 then 32 channels of 3x3 with
# stride 2 (10x10 -> 5x5 -> 3x3: 288 features), then 256 units. (RLlib's own 5x5 kernels: model.kernel=5.)
# 0.7x the MLP's end-to-end rate (docs/speed.md); model=cnn_padded keeps the whole 10x10 view (0.1x).
defaults:
  - /CNN_schema@_here_
  - _self_
_target_: marl_sp.models.CNN
channels: [16, 32]
kernel: 3
stride: 2
hidden: [256]
activation: relu
critic: local
critic_context: observations
