# CPU smoke grid: exercises the whole pipeline (grid -> cells -> report) in a few minutes on 2 CPU
# cores. Tiny horizon: these are NOT the paper's numbers and say nothing about the
# methods' relative merit.
#   mjx-vcf grid experiments/smoke.yaml --out results/smoke
name: smoke
note: "CPU smoke run (6k env steps per seed, 2 seeds): not paper numbers"
description: >-
  Pipeline check on the C-MuJoCo backend: SAC+HER and SAC+PER on FetchReach and FetchPush at
  6,000 env steps per seed, 2 seeds per cell, 4 envs per seed, batch 64. verified-cf is in the grid
  to show how a cell that needs a VLM is reported when no provider is configured. Reading it: on
  FetchReach HER solves the task by 6k steps and PER without HER does not; on FetchPush neither
  policy moves the block yet, so both score the same evaluation episodes (the same per seed and
  evaluation index for every method) in which the goal starts within 5 cm of the block: every
  logged mean return equals -50 x (1 - success), i.e. those episodes succeed from the first step.
envs: [FetchReach, FetchPush]
methods: [her, per, verified-cf]
seeds: [42, 123]
total_steps: 6000
backend: mujoco
num_envs: 4
overrides:
  warmup_steps: 400
  eval_every: 1200
  eval_episodes: 20
  checkpoint_every: 2400
  replay_capacity: 20000
  tensorboard: false
  sac:
    hidden: [256, 256]
    batch_size: 64
# No provider: the verified-cf cells are recorded as "not run: needs a VLM provider".
vlm:
  provider: null
