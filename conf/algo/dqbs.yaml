# Bellman step on B1, then SARSA steps (online net, detached) on the predecessors of the previous step.
name: dqbs
