# Bellman step on B1, then Bellman (target net, max) steps on the predecessors of the previous step.
name: backward_dqn
# in the report's tables and figures (torchrl_dqbs/train/catalog.py)
label: BackwardDQN
colour: "tab:orange"
