# Bellman step on B1, then SARSA steps (online net, detached) on the predecessors of the previous step.
name: dqbs
# in the report's tables and figures (torchrl_dqbs/train/report/catalog.py)
label: DQBS
colour: "tab:red"
# The iteration: see dqn.yaml.
steps: ${backward_steps}
chain: true
loss:
  _target_: torchrl.objectives.DQNLoss
  delay_value: true
backward_loss:
  _target_: torchrl_dqbs.objectives.SARSALoss
  delay_value: false  # r + gamma * Q(s', a') from the online network, detached
sampler: null
transform: null  # no replay-buffer transform
