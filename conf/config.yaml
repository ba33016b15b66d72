# python train.py env=acrobot algo=dqbs backward_steps=5
# Defaults reproduce the paper's code (its run.py); see docs/design.md.
defaults:
  # torchrl_dqbs/train/schema.py's Config: the type of every key below (Hydra refuses a value of
  # another type), checked further (ranges, rules between keys) before any work starts
  - schema
  - env: cartpole
  - algo: dqbs
  - network: mlp
  - buffer: random
  - logger: csv
  - _self_

seed: 227
# Gradient steps per iteration, the Bellman one included (1 = DQN): the algo's steps (algo=dqn: 1).
backward_steps: 3
# Transitions one iteration consumes; each step gets batch_size // algo.steps rows.
batch_size: 64
lr: 2e-3
# The update schedule. The defaults are the paper's: one env step (of each seed), one
# iteration, the target copied at every episode end. +preset=torchrl_recipe: TorchRL's DQN recipe's.
frames_per_batch: 1          # env steps collected before each round of iterations
updates_per_batch: 1         # iterations after each collected batch
# null: iterations start once the buffer holds batch_size transitions (the paper's); N: once
# each seed has stored N frames (a replay start, TorchRL's recipes' init_random_frames)
replay_start_frames: null
target_update_interval: null # null: a target copy at every episode end; N: every N iterations
gamma: 0.99
episodes: ${env.episodes}
# null: a run is `episodes` long. N: it also ends once it has collected N frames (at the end of
# that batch, with a last evaluation), whichever comes first: a frame budget, as TorchRL's recipes.
frames: null
device: cpu
# Continue the run in this run directory from its last checkpoint.
resume: false

# true: the gradient step (loss module, backward, optimizer step) runs torch.compile'd, as
# TorchRL's sota-implementations/dqn compiles its update (train/steps.py; docs/training.md).
compile: false


exploration:
  eps_init: 0.8
  eps_decay: 0.95  # epsilon *= eps_decay after every episode
  eps_end: 0.05
  # null: the decay per episode above (the paper's); N: linear from eps_init to eps_end over
  # N frames of each seed, as TorchRL's EGreedyModule anneals (eps_decay unused)
  annealing_frames: null

eval:
  interval: 5     # episodes between evaluations (and checkpoints)
  episodes: 5     # greedy episodes per evaluation
  gamma: 0.999    # discount of the reported return
  seed_offset: 1000000  # the evaluation env of seed s is seeded s + this (its episode i: + i)

progress: true    # tqdm bar over episodes

hydra:
  callbacks:
    refuse_links:  # before Hydra writes .hydra/ and train.log into the run directory
      _target_: torchrl_dqbs.train.cli.RefuseLinks
  job:
    name: train  # the log is train.log whichever entry point ran (train.py, dqbs-train)
    config:
      override_dirname:
        # the same command with resume=true lands in the same directory
        exclude_keys: [resume, progress, logger, +experiment, experiment, hydra.launcher.n_jobs]
  run:
    dir: outputs/${env.name}/${algo.name}-${buffer.name}/${hydra:job.override_dirname}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.override_dirname}
