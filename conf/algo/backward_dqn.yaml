# Bellman step on B1, then Bellman (target net, max) steps on the predecessors of the previous step.
name: backward_dqn
# in the report's tables and figures (torchrl_dqbs/train/report/catalog.py)
label: BackwardDQN
colour: "tab:orange"
# The iteration: see dqn.yaml.
steps: ${backward_steps}
chain: true
loss:
  _target_: torchrl.objectives.DQNLoss
  delay_value: true
backward_loss: null  # the same DQNLoss, its target network
sampler: null
transform: null  # no replay-buffer transform
