# A test-local algorithm: a chain of `steps` steps, Bellman on B1, then the test's own loss on
# the predecessors (tests/extension/losses.py); no file under torchrl_dqbs/ names it.
name: recorded_backward
label: Recorded
colour: "tab:grey"
steps: 3
chain: true
loss:
  _target_: torchrl.objectives.DQNLoss
  delay_value: true
backward_loss:
  _target_: tests.extension.losses.RecordingSARSALoss
sampler: null
