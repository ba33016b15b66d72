# The families of comparisons whose verdicts are Holm-corrected together (results/README.md,
# "Verdicts after correction"). Rebuild verdicts.csv and verdicts.md here with
#     python results/paper_analysis.py verdicts
# Paths are relative to this file.
figure2:
  about: >-
    The paper's question, per panel of its Figure 2 at 16 seeds: DQBS against DQN and each
    ablation, final return and area under the curve, every row of the results README's verdict
    table (both MountainCar settings, and the paper code's own prioritized replay).
  comparisons:
    - table: versus
      runs: [../comparison_16_seeds/cartpole/runs, ../comparison_16_seeds/acrobot/runs]
      # 16 fresh seeds (conf/experiment/replication.yaml, committed in 010c9d2 before the runs)
      replication: [../replication/cartpole/runs, ../replication/acrobot/runs]
    - table: versus
      runs: [../comparison_16_seeds/mountaincar/runs]
    - table: versus
      runs: [../comparison_16_seeds/mountaincar-paper-best/runs]
      setting: "+preset=paper_best"
    - table: versus
      runs: [../paper_buffer/cartpole/runs]
      # 16 fresh seeds (conf/experiment/replication.yaml, committed in 010c9d2 before the runs)
      replication: [../replication/paper_buffer/cartpole/runs]
    - table: versus
      runs: [../paper_buffer/acrobot/runs]
      # 16 fresh seeds (conf/experiment/replication.yaml, committed in 010c9d2 before the runs)
      replication: [../replication/paper_buffer/acrobot/runs]
ablations:
  about: >-
    The paper's ablations (backward steps, alpha, beta, buffer size) on the three envs, 4 seeds
    a setting: within each env x buffer, DQBS at each setting against each other setting.
  comparisons:
    - {table: settings, runs: [../ablations/backward_steps/runs]}
    - {table: settings, runs: [../ablations/backward_steps_acrobot/runs]}
    - {table: settings, runs: [../ablations/backward_steps_mountaincar/runs]}
    - table: settings
      runs: [../ablations/backward_steps_mountaincar_paper_best/runs]
      setting: "+preset=paper_best"
    - {table: settings, runs: [../ablations/alpha/runs]}
    - {table: settings, runs: [../ablations/alpha_acrobot/runs]}
    - {table: settings, runs: [../ablations/alpha_mountaincar/runs]}
    - {table: settings, runs: [../ablations/beta/runs]}
    - {table: settings, runs: [../ablations/beta_acrobot/runs]}
    - {table: settings, runs: [../ablations/beta_mountaincar/runs]}
    - {table: settings, runs: [../ablations/buffer_size/runs]}
    - {table: settings, runs: [../ablations/buffer_size_acrobot/runs]}
    - {table: settings, runs: [../ablations/buffer_size_mountaincar/runs]}
    - table: settings
      runs: [../ablations/buffer_size_mountaincar_paper_best/runs]
      setting: "+preset=paper_best"
beyond:
  about: >-
    Beyond the paper, does DQBS beat DQN: LunarLander-v3 (both buffers) and TorchRL's DQN
    recipe schedule on CartPole-v1, final return and area.
  comparisons:
    - table: versus
      runs: [../beyond/lunarlander/runs]
      # 16 fresh seeds (conf/experiment/replication.yaml, committed in 010c9d2 before the runs)
      replication: [../replication/lunarlander/runs]
    - table: versus
      runs: [../beyond/torchrl_recipe/runs]
      setting: "+preset=torchrl_recipe"
      # 16 fresh seeds (conf/experiment/replication.yaml, committed in 010c9d2 before the runs)
      replication: [../replication/torchrl_recipe/runs]
paper_buffer:
  about: >-
    Why the paper's prioritized Acrobot panel does not reproduce: each algorithm with the paper
    code's prioritized replay against itself with standard PER, CartPole-v0 and Acrobot-v1.
  comparisons:
    - table: paper_buffer
      runs: [../comparison_16_seeds/cartpole/runs, ../paper_buffer/cartpole/runs]
    - table: paper_buffer
      runs: [../comparison_16_seeds/acrobot/runs, ../paper_buffer/acrobot/runs]
