# Every cell of the paper's grid that needs no VLM, 8 methods x
# FetchPush / FetchPickAndPlace / FetchSlide x 3 seeds at 25.6k env steps per seed, as three packs
# (`--pack --jobs 3`: one packed program per env holds its 8 methods, so each env's physics is
# compiled once and stepped as one batch of 8 x 3 x 64 envs; 24 single-cell workers instead spent
# a whole call compiling: benchmarks/results/h100_2026-12-14/grid_jobs24_attempt.md). On an H100
# the three packs need ~11 min after start-up, i.e. two 10-minute runs on one host, the second
# resuming from the first's checkpoints (benchmarks/results/h100_2026-12-14/grid_pack_calls.md).
#   mjx-vcf grid experiments/gpu_session.yaml --out results/gpu_session --pack --jobs 3
# 25.6k steps is ~5% of the paper's 500k: expect near-zero success on Push / PickAndPlace / Slide.
# What it shows is every non-VLM method running end to end on the GPU with the grid's statistics,
# and the per-cell cost; within-horizon comparisons only.
name: gpu_session
note: "GPU grid: 25.6k env steps per seed (~5% of the paper's 500k); within-horizon comparisons only"
description: >-
  uniform, per, her, her+per, semantic-per (geometric localiser), vlm-rb (geometric scores),
  oracle-cf and geometric-cf on FetchPush, FetchPickAndPlace and FetchSlide; 25.6k env steps per
  seed, seeds 42, 123, 999, MJX backend, 64 envs per seed, evaluation every 6.4k steps on 20 fresh
  episodes per seed.
envs: [FetchPush, FetchPickAndPlace, FetchSlide]
methods: [uniform, per, her, her+per, semantic-per, vlm-rb, oracle-cf, geometric-cf]
seeds: [42, 123, 999]
total_steps: 25600        # 8 rounds of 64 envs x 50 steps
backend: mjx
num_envs: 64
overrides:
  warmup_steps: 6400
  eval_every: 6400
  eval_episodes: 20
  checkpoint_every: 12800
  replay_capacity: 51200    # every transition of the run plus the counterfactual episodes
  tensorboard: false
