# TorchRL's ConvNet on channels-last image observations [H, W, C] (MinAtar's), then an MLP
# head: the MinAtar paper's DQN (Young and Tian 2019), a 16-channel 3x3 convolution and a
# 128-unit layer. The build passes in_features (the channels) and out_features (the actions).
# Lanes cannot stack it: a seed list trains its seeds one by one.
_target_: torchrl_dqbs.modules.ConvQNetwork
num_cells: [16]
kernel_sizes: [3]
strides: [1]
head_cells: [128]
