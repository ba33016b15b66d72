# backward_steps Bellman steps, each on a fresh base batch of batch_size // backward_steps rows.
name: multibatch_dqn
# in the report's tables and figures (torchrl_dqbs/train/catalog.py)
label: MultiBatchDQN
colour: "tab:green"
