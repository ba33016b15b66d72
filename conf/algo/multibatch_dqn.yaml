# backward_steps Bellman steps, each on a fresh base batch of batch_size // backward_steps rows.
name: multibatch_dqn
# in the report's tables and figures (torchrl_dqbs/train/report/catalog.py)
label: MultiBatchDQN
colour: "tab:green"
# The iteration: see dqn.yaml.
steps: ${backward_steps}
chain: false
loss:
  _target_: torchrl.objectives.DQNLoss
  delay_value: true
backward_loss: null
sampler: null
transform: null  # no replay-buffer transform
