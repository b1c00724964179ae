# The grid that fits ONE 30-minute GPU budget (30 min of GPU time, 10 min per command,
# the machine kept warm between commands): the three Fetch tasks x SAC+HER, the geometric-CF
# baseline and the oracle-CF upper bound at 50k env steps per seed, 3 seeds. verified-cf and
# vlm-cf run too when a VLM provider is configured (--vlm-provider; ANTHROPIC_API_KEY on the
# machine), otherwise they are reported "not run: needs a VLM provider".
# 50k steps is a tenth of the paper's 500k: expect low success on Push / PickAndPlace / Slide;
# the point is a complete, within-horizon grid with the pipeline's statistics on real GPU runs.
# Run it in time-limited calls that resume (see experiments/README.md, "GPU").
name: gpu_budget
note: "GPU budget grid: 50k env steps per seed (a tenth of the paper's 500k); within-horizon comparisons only"
description: >-
  SAC+HER, geometric-CF and oracle-CF (plus verified-CF / VLM-CF with a provider) on FetchPush,
  FetchPickAndPlace and FetchSlide, 50k env steps per seed, seeds 42, 123, 999, MJX backend,
  128 envs per seed, evaluation every 12.8k steps on 20 fresh episodes per seed.
envs: [FetchPush, FetchPickAndPlace, FetchSlide]
methods: [her, geometric-cf, oracle-cf, verified-cf, vlm-cf]
seeds: [42, 123, 999]
total_steps: 51200        # 8 rounds of 128 envs x 50 steps
backend: mjx
num_envs: 128
overrides:
  warmup_steps: 6400
  eval_every: 12800
  eval_episodes: 20
  checkpoint_every: 12800
  replay_capacity: 102400   # holds every transition of a 51.2k-step run: same as 1M at this horizon
  tensorboard: false
vlm:
  provider: null
  model: claude-opus-4-7
  budget_usd: 5.0
  per_call_cap_usd: 0.05
