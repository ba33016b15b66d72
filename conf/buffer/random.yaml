name: random
size: 100000
# The sampler, built with hydra.utils.instantiate(sampler, backward_steps=k), k the algorithm's
# chain length (1 for dqn and multibatch_dqn, where BackwardSampler is TorchRL's RandomSampler:
# the same draws). A buffer of your own is a file here with its own _target_.
sampler:
  _target_: torchrl_dqbs.samplers.BackwardSampler
