# experiments/cpu_cf.yaml on FetchSlide only, three times longer (60k env steps per seed, ~25 min
# per cell on a 2-core CPU with --jobs 2):
#   mjx-vcf grid experiments/cpu_cf_slide60k.yaml --out results/cpu_cf_slide60k --jobs 2
name: cpu_cf_slide60k
note: "CPU run, 60k env steps per seed (12% of the paper's 500k): early-training comparison only"
description: >-
  SAC+HER vs oracle-CF (HER + Semantic PER + verified scripted-controller counterfactuals) on
  FetchSlide, 60k env steps per seed, seeds 42, 123, 999, C-MuJoCo backend, 16 envs
  per seed, evaluation every 3.2k steps on 20 fresh episodes per seed.
envs: [FetchSlide]
methods: [her, oracle-cf]
seeds: [42, 123, 999]
total_steps: 60000
backend: mujoco
num_envs: 16
overrides:
  warmup_steps: 4000
  eval_every: 3200
  eval_episodes: 20
  checkpoint_every: 12800
  replay_capacity: 100000
  tensorboard: false
