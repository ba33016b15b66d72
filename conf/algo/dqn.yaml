# One Bellman step on batch_size rows per iteration; backward_steps is ignored.
name: dqn
# in the report's tables and figures (torchrl_dqbs/train/catalog.py)
label: DQN
colour: "tab:blue"
