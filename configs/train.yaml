# SAC on the hvmp via-point environment: `python -m trainers.train [overrides]`.
#
# Values reproduce the thesis's Table A.1, except the budget: collector.total_frames is short so that
# `make train` finishes in a few minutes on a laptop CPU. The thesis's 500k-step runs are in
# configs/experiment/; the tuned fast settings are `preset=fast`. docs/training.md explains every section.
defaults:
  - _self_
  - mp: vmp
  - phase: relu
  - dataset: angle
  - logger: csv
  - preset: null      # preset=fast: the settings tuned for wall-clock speed (configs/preset/fast.yaml)
  - experiment: null  # experiment=table4_3_angle: a thesis table's cells as one sweep (configs/experiment/)
  - override hydra/launcher: sequential  # sweeps: every cell's config on disk before the first trains

seed: 0          # seeds torch, numpy, python and the training envs: same seed, same run on the same number of
                 # threads (runs trained in one process share torch's stream: exploration noise, replay
                 # sampling; each keeps its scenes)
device: cpu      # networks and replay buffer: cpu | cuda | cuda:N | auto (cuda when available)
threads: auto    # torch intra-op threads. auto: 1 for a single run (its small products gain ~5 % from more),
                 # the cores shared out between processes for runs stacked in one (hydra/launcher=batched: 1.4x
                 # for 12 runs on 2 cores); the planner 1; null: torch's default
keep_freed_memory: true  # glibc keeps freed blocks for reuse instead of unmapping them: no page faults on the
                 # step's buffers every step (1.2-1.5x for 12 stacked runs; trainers/allocator.py); the process
                 # then holds its peak memory
resume: null     # a run directory: continue that run in place from its last checkpoint
imports: []      # Python modules imported before the config is checked, e.g. imports=[my_lab.terms]: their
                 # register_* calls (datasets, phases, lower layers, activations, reward terms) then reach
                 # the command line, and evaluate/plot import them again from the run's saved config

env:
  num_envs: 1    # batched training environments; the thesis trains on one
  device: cpu    # where the batched MP conditioning runs
  overrides: {}  # envs.ViaPointConfig fields, e.g. `+env.overrides.k_speed=0.5`; unknown ones fail at start

network:
  hidden_sizes: [256, 256]  # actor and each Q network (stable-baselines3's SAC default, used by the thesis)
  activation: relu          # relu | tanh | elu
  critic_layer_norm: false  # LayerNorm after every hidden layer of the Q networks (RLPD); equal widths only
  scale_lb: 1.0e-4          # lower bound of the policy's std before tanh, keeps log-probabilities finite
  # The dtype of the networks' hidden matrix products in gradient steps (cast as torch.autocast would; the input
  # and output layers, parameters, Adam and the loss arithmetic stay float32; acting, evaluation and test stay
  # float32): float32 | bfloat16 |
  # auto (bfloat16 where the device multiplies it natively: CPUs with AVX512-BF16 or AMX, CUDA GPUs from
  # compute capability 8.0; else float32). Emulated bfloat16 is slower than float32. docs/training.md.
  matmul_dtype: float32

optim:
  lr: 3.0e-4       # Adam, for actor, critics and entropy coefficient (Table A.1)
  batch_size: 256  # transitions per gradient step (Table A.1)
  utd_ratio: 1.0   # gradient steps per collected transition (Table A.1: train freq 1, gradient steps 1)

loss:
  gamma: 0.99            # discount per macro step (Table A.1), or per demonstration duration (discount: time)
  discount: step         # step: gamma per macro step, as the thesis trains | time: gamma^dt, the semi-MDP discount
  tau: 0.005             # targets <- (1 - tau) targets + tau online, every gradient step (Table A.1)
  alpha_init: 1.0        # initial entropy coefficient, tuned automatically from there (Table A.1)
  target_entropy: 0.25   # 1 / dim(action) (Table A.1); "auto": TorchRL's -dim(action), see the note below
  # A policy whose best actions lie at the action bounds cannot keep an entropy of 0.25 and oscillates;
  # "auto" lets it settle (docs/results.md: Sine, ProMP, exp phase).
  loss_function: l2      # Q regression loss: l2 | l1 | smooth_l1
  num_qvalue_nets: 2     # clipped double-Q
  # The critics in a Python loop instead of one torch.vmap (SACLoss's deactivate_vmap; same arithmetic):
  # vmap's per-op overhead outweighs its batching for 2 small MLPs on a CPU (benchmarks/profile_update.py,
  # 1 thread: 1.10x / 1.03x faster step at 256 x 256 / 128 x 128 on the quiet 2-core machine, 1.26x with the
  # other core busy; neutral with K runs in one process). Set false where vmap wins (measure on your device).
  deactivate_vmap: true
  # All critics in one batched forward that reads their stacked parameters (trainers/factory.py: _FusedCritics;
  # same values and gradients): no vmap and no parameter swaps, 1.1x faster steps at 256 x 256 on one CPU
  # thread (docs/training.md). With it on, deactivate_vmap no longer matters for the critics.
  fused_critics: true

collector:
  total_frames: 5_000                 # budget in env (macro) steps; the thesis trains 500_000 (Table A.1)
  frames_per_batch: ${env.num_envs}   # env steps per collector iteration, a multiple of env.num_envs
  init_random_frames: 100             # learning starts: uniform random actions, no updates (Table A.1)
  # Runs trained in one process (hydra/launcher=batched) that share a cell (dataset, MP, phase, env; seeds may
  # differ) step one batched environment with one stacked policy call, instead of one environment step and
  # one policy call per run; each run still stores, logs and checkpoints its own rows, and its rows draw their
  # scenes from a generator of their own, seeded by the run's seed (docs/training.md).
  batch_runs: true

replay_buffer:
  size: 1_000_000   # transitions kept (Table A.1)
  storage: tensor   # tensor: LazyTensorStorage (memory) | memmap: LazyMemmapStorage (<run dir>/replay_buffer)

logger:
  interval: 250       # env steps between train/* rows (every row averages the episodes since the last one)
  progress_bar: true  # tqdm bar: steps, rate, ETA and the latest success rate
  video: false        # log one evaluation episode as a video at every evaluation (logger.log_video): CSV writes
                      # it under logs/videos, wandb shows it (needs moviepy)

checkpoint:
  interval: 1_000      # env steps between checkpoints (a multiple of logger.interval); the last one always
  replay_buffer: true  # include the replay buffer so a resumed run continues where it stopped (larger files)

eval:
  interval: 1_000       # env steps between deterministic evaluations (multiple of logger.interval), 0: never
  episodes: 100         # episodes per evaluation, in parallel, from the same seeded start states every time
  seed: 12_345          # seed of the evaluation scenes, independent of the training seed
  max_episode_steps: 50 # macro steps after which an unfinished episode is cut off (and counts as a failure)
  test_episodes: 300    # scenes of the final test, one episode each (thesis 4.1: 1000 macro steps, ~450-625 episodes)
  test_seed: 2_024      # seed of the test scenes: not the evaluation seed, whose curves chose the budgets
  test_at_end: true     # run the final test when training ends and write test.csv / test.md

# The reference planner (trainers/plan.py): cross-entropy method on the environment's own dynamics, run on the
# test scenes. Its r is the "planner r" row of every test table; `python -m trainers.plan` prints its table.
planner:
  candidates: 128        # action sequences per scene and iteration
  iterations: 25         # CEM iterations of a fresh plan
  replan_iterations: 8   # CEM iterations of a warm-started re-plan (receding horizon)
  horizon: 6             # macro steps per sequence
  elites: 12             # sequences the Gaussian is refitted to
  kept_elites: 4         # best sequences kept unchanged in the next population
  init_std: 0.6          # initial std of every action dimension
  min_std: 0.02          # floor of the std
  momentum: 0.3          # weight of the old mean and std in a refit
  receding: true         # re-plan at every macro step (false: one open-loop plan per episode)
  seed: 0                # seed of the sampling noise
  dt_starts: [0.0]       # initial means of the duration action of a fresh plan (one CEM run each, best kept);
                         # [0.0, -0.8] also searches many short segments (docs/quality.md: a stronger reference)
# Planner episodes as prior data (trainers/planner_data.py, RLPD's symmetric sampling); off in the thesis's setup.
planner_data:
  scenes: 0              # training scenes the planner solves before training; their transitions join every batch
  ratio: 0.5             # share of every gradient step's batch drawn from the planner's transitions
  bc_weight: 0.0         # weight of behaviour cloning (policy mode vs planner action) in the actor loss
  pretrain_steps: 0      # gradient steps on planner batches alone before online training (needs scenes > 0)
  pretrain_bc_weight: 1.0  # behaviour-cloning weight of those steps (on every row of their batches)
  seed_offset: 1_000_000 # the planner's scenes come from seed + this: never the evaluation or test scenes
plan_cache_dir: runs/plans  # planner results per cell, scene seed and planner settings (null: never cached)

compile:
  enabled: auto         # torch.compile the gradient step's objective: true | false | auto (runs of >= min_updates
                        # gradient steps, on a device torch.compile can generate code for; a failed compilation
                        # then runs eager with a warning). Measured on the 2-core CPU
                        # (benchmarks/bench_runs_per_process.py --compile, quiet, 1 thread): Table A.1's 256 x 256
                        # step 1.33x faster (1.37x with every product bfloat16, session 10), preset=quality's 128 x 128 2.08x,
                        # after ~28 s of compiling. Several runs in one process are never compiled. A compiled
                        # step uses SACLoss's vmap whatever loss.deactivate_vmap says (trainers/factory.py says why)
  min_updates: 15_000   # auto: compile runs of at least this many gradient steps (compiling paid for itself after
                        # 4.7k-11k steps in those measurements)
  mode: null            # torch.compile mode: null (default) | reduce-overhead | max-autotune
  # Recompute elementwise results (ReLU's masks) in the backward instead of saving them (AOTAutograd's
  # aggressive_recomputation). AOTAutograd may save ReLU's masks as booleans, and on the 2-core CI machine's CPU
  # inductor writes booleans ~17x slower than eager torch: when the whole update was compiled, those kernels
  # were 4 of its 5 ms of generated code. The objective compiled alone (now) saved none at 256 x 256, and
  # recomputing still made its step 1.09x faster there (benchmarks/profile_compile.py). Measured on a CPU only
  recompute: true
  # Also compile the training environment's dynamics (envs.ViaPointEnv.compile) whenever the gradient step is
  # compiled and env.num_envs <= 256: a macro step is ~400 small tensor operations (VMP, N = 1), fused into a few kernels.
  # benchmarks/bench_env.py --threads 1 --compile on the 2-core CPU, VMP: 3.16x the macro steps/s at N = 1,
  # 2.98x at 64; at 1024 and more rows compiled code is slower (0.88x), so those stay eager. Evaluation and
  # planner environments stay eager (they run rarely, at other batch sizes)
  env: true
  # And the collector's policy (TorchRL's compile_policy): at one row a 256 x 256 actor is mostly module overhead
  policy: true

# A single run writes to runs/<dataset>/<mp>-<phase>/seed=<seed>/<time>/; each cell of a sweep (-m) to a
# sub-directory named after its overrides, e.g. runs/sweeps/<time>/dataset=angle,mp=vmp,phase=relu,seed=1/.
hydra:
  run:
    dir: "${hvmp_resumed:${resume},${resume},'runs/${dataset.name}/${mp.name}-${phase.name}/seed=${seed}/${now:%Y-%m-%d_%H-%M-%S}'}"
  sweep:
    dir: runs/sweeps/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hvmp_run_dirname:${hydra.job.override_dirname}}  # long override lists: shortened + hash
  # `resume=<run dir>` continues in that directory; keep hydra's record of the original launch there.
  # A fresh launch into a directory holding a checkpoint is refused; it must not overwrite the record either.
  output_subdir: ${hvmp_launch_record:${resume},${oc.select:hydra.runtime.output_dir,null},.hydra/resumed,.hydra}
  job:
    config:
      override_dirname:
        exclude_keys: [resume, logger, logger.progress_bar, logger.video, hydra/launcher, plan_cache_dir]
