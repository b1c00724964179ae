# The counterfactual channel's learning comparison at the scale a 2-core CPU affords: oracle-CF (the verifier fed by
# the privileged scripted controller from each fork) against plain SAC+HER on FetchPush and
# FetchSlide, 3 seeds, 20k env steps per seed, C-MuJoCo backend, 16 envs per seed.
#   mjx-vcf grid experiments/cpu_cf.yaml --out results/cpu_cf --jobs 2
# 20k steps is 4% of the paper's 500k: HER alone has barely started on Push and not on Slide; what
# the run can show is whether verified counterfactual episodes enter the buffer from the first
# rounds (acceptance-rate curve) and whether that moves early success. Not paper numbers.
name: cpu_cf
note: "CPU run, 20k env steps per seed (4% of the paper's 500k): early-training comparison only"
description: >-
  SAC+HER vs oracle-CF (HER + Semantic PER + verified scripted-controller counterfactuals) on
  FetchPush and FetchSlide, 20k env steps per seed, seeds 42, 123, 999, C-MuJoCo backend, 16 envs
  per seed, evaluation every 3.2k steps on 20 fresh episodes per seed.
envs: [FetchPush, FetchSlide]
methods: [her, oracle-cf]
seeds: [42, 123, 999]
total_steps: 20000
backend: mujoco
num_envs: 16
overrides:
  warmup_steps: 4000
  eval_every: 3200
  eval_episodes: 20
  checkpoint_every: 6400
  replay_capacity: 40000
  tensorboard: false
