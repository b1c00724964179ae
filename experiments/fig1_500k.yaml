# The paper's Figure 1 at its primary budget, 500k env steps per seed for every method (so every
# bar is a within-horizon comparison), with the paper's protocol: seeds 42, 123, 999, evaluation
# every 10k steps on 20 fresh episodes per seed. RESULTS.md sets the paper's values beside ours;
# the paper's HER@250k is read off the same HER curves (its 250k evaluation is what a 250k run logs).
# The VLM rows stay "not run: needs a VLM provider" unless one is configured (--vlm-provider).
#   mjx-vcf grid experiments/fig1_500k.yaml --out results/fig1_500k --jobs 2
#   mjx-vcf report results/fig1_500k
#
# 200 envs per seed: one round (200 envs x the 50-step episode) is exactly 10k env steps per seed, so
# the evaluations fall on the paper's 10k grid, the 250k point exists, and the 10k warm-up is one round.
# UTD 1 (one update per env step), so a cell's 1.5M updates (500k x 3 seeds) are set by the horizon,
# not by the env count; more envs only mean fewer (launch-bound) physics steps.
#
# Cost, from measured round times (MJX, Fetch's Newton 100/50, 3 seeds vmapped, jax 0.11.2):
# - FetchPush SAC+HER alone on an H200 learned at 2,360 env-steps/s over the 3 seeds with 128 envs
#   per seed and 3,840 with 512 (benchmarks/results/h200_2026-12-13, .../h200_2026-12-14/push_her_n512):
#   500k x 3 seeds = 1.5M env steps is 6.5-10.6 min of learning per cell, plus ~2.5 min of compile
#   and evaluations; the counterfactual cells add their verifier rollouts.
# - Three packs of 8 methods at 64 envs sharing one H100 ran 42-67 s per round of 8 x 3 x 3,200 env
#   steps (benchmarks/results/h100_2026-12-14/grid_pack_calls.md): ~4,600 env-steps/s for the GPU.
# So the 24 cells that need no VLM (36M env steps) need about 2.2-4.5 GPU-hours; the FetchSlide row's
# five priority cells about 30-60 min.
#
# On GPU hosts held only for short stretches (e.g. 10-minute commands, 30 minutes a host): a checkpoint holds
# each seed's replay buffer (too large to carry between hosts), so a cell must finish on the host
# that started it. One unit = two cells of one env as two workers sharing the GPU (`--jobs 2`),
# ~20-25 min, i.e. two or three back-to-back calls on the warm host, each stopping at a checkpointed
# round boundary before its limit (`--time-limit`) and the next resuming from /tmp/runs. Every call
# returns the run directories without checkpoints (benchmarks/gpu_session.sh `fig1` part), so a
# finished cell is kept even if the host is taken back; commit them under results/fig1_500k and
# `bash benchmarks/device_prep.sh` carries them to the next host, whose grid skips them.
# Order (partial results useful first; FIG1_ONLY names a unit):
#   1. env=FetchSlide,method=her,method=oracle-cf        5. env=FetchPush,method=her,method=oracle-cf
#   2. env=FetchSlide,method=geometric-cf,method=semantic-per
#   3. env=FetchSlide,method=per,method=uniform          6-8. FetchPush as 2-4
#   4. env=FetchSlide,method=her+per,method=vlm-rb       9-12. FetchPickAndPlace as 1-4
#   FIG1_ONLY=env=FetchSlide,method=her,method=oracle-cf BUDGET=570 bash benchmarks/gpu_session.sh fig1
name: fig1_500k
description: >-
  Final evaluation success on FetchSlide, FetchPush and FetchPickAndPlace, every method trained
  for 500k env steps per seed (seeds 42, 123, 999) with SAC (+HER where the method relabels),
  evaluated every 10k env steps on 20 fresh episodes per seed; MJX backend, 200 envs per seed.
  semantic-per and vlm-rb score with the geometric localiser (hand-written rules, no VLM);
  oracle-cf proposes from privileged simulator state, geometric-cf from geometric rules.
envs: [FetchSlide, FetchPush, FetchPickAndPlace]
methods: [uniform, per, her, her+per, semantic-per, vlm-rb, oracle-cf, geometric-cf, verified-cf, vlm-cf]
seeds: [42, 123, 999]
total_steps: 500k
backend: mjx
num_envs: 200
overrides:
  warmup_steps: 10000
  eval_every: 10000
  eval_episodes: 20
  checkpoint_every: 50000
  tensorboard: false
vlm:
  provider: null            # anthropic | openai-compatible | replay (or --vlm-provider)
  model: claude-opus-4-7
  budget_usd: 40.0
  per_call_cap_usd: 0.05
table1:
  probe_dirs: [runs/vlm_probe]
