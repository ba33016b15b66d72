# TorchRL's MLP on the observation vector: the paper's 64x64 ReLU network. The build passes
# in_features (the observation's size) and out_features (the number of actions).
_target_: torchrl.modules.MLP
num_cells: [64, 64]
activation_class:
  _target_: hydra.utils.get_class
  path: torch.nn.ReLU
