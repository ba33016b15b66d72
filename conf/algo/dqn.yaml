# One Bellman step on batch_size rows per iteration; backward_steps is ignored.
name: dqn
# in the report's tables and figures (torchrl_dqbs/train/report/catalog.py)
label: DQN
colour: "tab:blue"
# The iteration (torchrl_dqbs/schedule.py): `steps` gradient steps of batch_size // steps rows;
# chain: one chain drawn whole (step j the predecessors of step j - 1), else a fresh batch per
# step. loss: step 0's loss module, backward_loss: steps 1..'s (null: step 0's module), each
# built on the Q-network with action_space and reduction. sampler: null, the buffer's.
steps: 1
chain: false
loss:
  _target_: torchrl.objectives.DQNLoss
  delay_value: true  # the target network, copied at every episode end
backward_loss: null
sampler: null
transform: null  # no replay-buffer transform
