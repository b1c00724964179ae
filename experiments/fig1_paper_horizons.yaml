# Figure 1 at the paper's MIXED horizons (Figure 1's caption): Uniform and PER at 3M, HER at 250k,
# vlm-cf and verified-cf at 500k, Oracle-CF at 250k (Push, Slide) or 1M (PickAndPlace); the
# geometric-CF baseline at 250k (Main findings (ii)). Bars with different stamps are
# sample-efficiency statements, not within-horizon comparisons (paper §4, "Horizon caveat").
# The 3M cells alone are ~6x a 500k cell: ~12 GPU-hours for the whole grid.
#   mjx-vcf grid experiments/fig1_paper_horizons.yaml --out results/fig1_paper_horizons
name: fig1_paper_horizons
description: >-
  The paper's Figure 1 budgets, to set our numbers beside the paper's at the same horizons
  (HER@250k and PER@3M on FetchSlide, verified-CF / VLM-CF at 500k).
envs: [FetchPush, FetchPickAndPlace, FetchSlide]
methods: [uniform, per, her, oracle-cf, geometric-cf, verified-cf, vlm-cf]
seeds: [42, 123, 999]
total_steps: 500k
horizons:
  uniform: 3M
  per: 3M
  her: 250k
  geometric-cf: 250k
  oracle-cf: {default: 250k, FetchPickAndPlace: 1M}
backend: mjx
num_envs: 128
overrides:
  eval_every: 10000
  eval_episodes: 20
  checkpoint_every: 51200
  tensorboard: false
vlm:
  provider: null
  model: claude-opus-4-7
  budget_usd: 40.0
  per_call_cap_usd: 0.05
table1:
  probe_dirs: [runs/vlm_probe]
