# Figure 1 at ONE training horizon for every method (500k env steps per seed, the paper's primary
# budget), so every bar is a within-horizon comparison. GPU (MJX backend); 3 seeds vmapped per cell.
#   mjx-vcf grid experiments/fig1.yaml --out results/fig1 --vlm-provider anthropic   # needs ANTHROPIC_API_KEY
# Without a provider the verified-cf / vlm-cf cells are reported "not run: needs a VLM provider".
# Cost (H200, measured for SAC+HER at 128 envs: ~2,200 env-steps/s over 3 seeds): ~11-13 min per
# cell incl. compilation, ~3.5 h for the 15 cells that need no VLM; CF cells cost more.
name: fig1
description: >-
  Final evaluation success on the three Fetch tasks, every method trained for 500k env steps per
  seed (seeds 42, 123, 999), evaluated every ~10k steps on 20 fresh episodes per seed.
envs: [FetchPush, FetchPickAndPlace, FetchSlide]
methods: [uniform, per, her, oracle-cf, geometric-cf, verified-cf, vlm-cf]
seeds: [42, 123, 999]
total_steps: 500k
backend: mjx
num_envs: 128
overrides:
  eval_every: 10000
  eval_episodes: 20
  checkpoint_every: 51200
  tensorboard: false
vlm:
  provider: null            # anthropic | openai-compatible | replay (or --vlm-provider)
  model: claude-opus-4-7    # Table 2 deploys GPT-4o (gpt-4o-2024-08-06) via an openai-compatible endpoint
  budget_usd: 20.0
  per_call_cap_usd: 0.05
table1:
  probe_dirs: [runs/vlm_probe]
  contrast: ["ACHIEVED_GOAL/anthropic:claude-opus-4-7", "ACHIEVED_GOAL/openai-compatible:gpt-4o-2024-08-06"]
