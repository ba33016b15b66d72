# Episodic Backward Update (Lee, Choi and Chung 2019): one gradient step per iteration on the
# next batch_size rows of whole stored episodes, each walked from its last transition back to
# its first; each row's target mixes its successor's fresh target in (EBULoss, beta).
name: ebu
# in the report's tables and figures (torchrl_dqbs/train/report/catalog.py)
label: EBU
colour: "tab:purple"
# The iteration: see dqn.yaml. An episode spans successive iterations (the sampler's stream),
# not the steps of one chain.
steps: 1
chain: false
loss:
  _target_: torchrl_dqbs.objectives.EBULoss
  beta: 0.5  # the official code's
  delay_value: true  # Q~ from the target network, copied at every episode end
backward_loss: null
sampler:
  _target_: torchrl_dqbs.samplers.EpisodeBackwardSampler
transform: null
