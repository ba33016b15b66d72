# n-step DQN: dqn.yaml's single Bellman step on n-step transitions, which the buffer's
# transform writes; backward_steps is ignored.
name: nstep_dqn
# in the report's tables and figures (torchrl_dqbs/train/report/catalog.py)
label: n-step DQN
colour: "tab:brown"
# The iteration: see dqn.yaml.
steps: 1
chain: false
loss:
  # TD(0) at gamma reads each row's "steps_to_next_obs" k: r_t + ... + gamma^(k-1) r_(t+k-1)
  # + gamma^k max_a Q_target(s_(t+k), a), no bootstrap where s_(t+k) is terminal
  _target_: torchrl.objectives.DQNLoss
  delay_value: true
backward_loss: null
sampler: null
# A replay-buffer transform, applied to every write (docs/training.md, Keys): TorchRL's
# MultiStepTransform writes each stored row's n-step reward (within its episode), the next
# observation n steps on (at an episode end, the end's), and "steps_to_next_obs", holding the
# last n steps until their successors come (the checkpoint carries them).
transform:
  _target_: torchrl.envs.transforms.MultiStepTransform
  n_steps: 3  # Rainbow's n (Hessel et al. 2018), the common choice with DQN
  gamma: ${gamma}
  # []: every "next" entry, the done flags too, is the window's last step's, so a row whose
  # window ends in a termination does not bootstrap (TorchRL's default keeps the row's own
  # flags, which bootstrap from the terminal observation)
  done_keys: []
