# Two 3x3 conv layers padded to keep the 10x10 view (3,200 features into the first linear layer):
# about ten times the cost of model=cnn or model=mlp per sample.
defaults:
  - /CNN_schema@_here_
  - _self_
_target_: marl_sp.models.CNN
channels: [32, 32]
kernel: 3
stride: 1
hidden: [256]
activation: relu
critic: local
critic_context: observations
