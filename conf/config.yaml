# python train.py env=acrobot algo=dqbs backward_steps=5
# Defaults reproduce the paper's code (its run.py); see docs/design.md.
defaults:
  # torchrl_dqbs/train/schema.py's Config: the type of every key below (Hydra refuses a value of
  # another type), checked further (ranges, rules between keys) before any work starts
  - schema
  - env: cartpole
  - algo: dqbs
  - buffer: random
  - logger: csv
  - _self_

seed: 227
# Gradient steps per iteration, the Bellman one included (1 = DQN). Ignored by algo=dqn.
backward_steps: 3
# Transitions one iteration consumes; each step gets batch_size // backward_steps rows.
batch_size: 64
lr: 2e-3
# The update schedule. The defaults are the paper's: one env step (of each seed), one
# iteration, the target copied at every episode end. +preset=torchrl_recipe: TorchRL's DQN recipe's.
frames_per_batch: 1          # env steps collected before each round of iterations
updates_per_batch: 1         # iterations after each collected batch
target_update_interval: null # null: a target copy at every episode end; N: every N iterations
gamma: 0.99
episodes: ${env.episodes}
# null: a run is `episodes` long. N: it also ends once it has collected N frames (at the end of
# that batch, with a last evaluation), whichever comes first: a frame budget, as TorchRL's recipes.
frames: null
device: cpu
# Continue the run in this run directory from its last checkpoint.
resume: false

# How a list of seeds (seed=[...], one lane each) runs in one process. batched: the policy
# forward, the gradient steps, the replay draws (priorities included) and the evaluations batched across
# lanes; a lane is its single run in distribution, not in bits (train/batched.py; not with
# buffer=paper_prioritized). exact: each lane bit for bit its single run (the test oracle; the
# committed results). auto (the default): batched wherever it covers the job, else exact.
# Every run directory's provenance.json says which mode made it.
lanes: auto

# auto (the default): train/fused.py's written-out gradient steps and policy on private
# PyTorch/TorchRL members wherever they cover the run (device=cpu; not buffer=paper_prioritized),
# else the public path; the same bits either way (tests), faster on CPU (docs/benchmarks.md).
# false: the public path, the oracle: gradient steps call DQNLoss / SARSALoss, loss.backward()
# and Adam(fused=True).step(), the collector's policy is TorchRL's QValueActor + EGreedyModule
# (lanes, either mode: the loss modules on [lanes, rows] batches, each lane's mean; public APIs only).
# true: the written-out steps, refused with one line where they do not cover the run.
# A checkpoint resumes under any of them.
fused: auto
# true: each gradient step, Adam's update included, is train/fused.py's written-out step compiled
# as one torch.compile'd graph (the same algorithm, not the same bits; 1.5x cheaper per step on
# CPU, after a compilation of ~15 s, 2-3 s from inductor's cache, in the first steps: pays off in
# long runs only; docs/training.md). Opt-in, device=cpu, one seed; whatever fused says.
compile: false

network:
  num_cells: [64, 64]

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
  job:
    config:
      override_dirname:
        # the same command with resume=true lands in the same directory
        exclude_keys: [resume, progress, logger, +experiment, experiment, hydra.launcher.n_jobs]
  run:
    dir: outputs/${env.name}/${algo.name}-${buffer.name}/${hydra:job.override_dirname}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.override_dirname}
