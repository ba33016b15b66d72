# Bellman step on B1, then SARSA steps (online net, detached) on the predecessors of the previous step.
name: dqbs
# in the report's tables and figures (torchrl_dqbs/train/catalog.py)
label: DQBS
colour: "tab:red"
