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
# - Measured since, on an H200 (2026-12-24, benchmarks/results/h200_2026-12-24_1155utc/): this
#   file's FetchPush pack of the 8 methods at 200 envs x 3 seeds learns at 50.2 s per 10k-step
#   round on MJX-JAX (20.4 s on warp), 4.72x the `her` cell alone (10.6 s; 4.3 s on warp), and
#   compiles in 146 s + 61 s for its evaluation (39 s + 9 s on warp).
# So the 24 cells that need no VLM are three packs of 50 rounds each: about 42 min of rounds per
# pack on MJX-JAX (~2.1 GPU-hours for the three, plus compile and evaluations; Slide's and
# PickAndPlace's physics are not timed at this size), ~17 min per pack on warp.
#
# GPU plan: ONE PACK PER ENV (`--pack`). The 8 methods that need no VLM share every setting but
# their method numbers, so each env's 8 cells are one packed program whose 8 x 3 seeds are the 24
# members of one vmapped learner: one update scan per vector step instead of eight
# (mjx_vcf/program/group.py). On the H200 that costs 0.59 of a cell's round per cell, not the
# ~1/8 hoped for: 24 members' SAC updates are not launch-bound, and the pack's round also holds
# the two counterfactual members' verifier rollouts. On a GPU the members equal their single runs
# to float rounding, not bit for bit (benchmarks/results/h200_2026-12-24_1155utc/reduction_width_nvidia_h200.json).
#
# A checkpoint holds each seed's replay buffer (too large to carry between hosts), so a pack must
# finish on the host that started it; each call stops at a checkpointed round boundary before its
# limit (`--time-limit`) and the next resumes from /tmp/runs. Every call returns the run directories
# without checkpoints (benchmarks/gpu_session.sh `fig1` part), so finished cells are kept even if
# the host is taken back; commit them under results/fig1_500k and `bash benchmarks/device_prep.sh`
# carries them to the next host, whose grid skips them. Order (one env's pack per unit):
#   1. env=FetchSlide,method=uniform,method=per,method=her,method=her+per,method=semantic-per,method=vlm-rb,method=oracle-cf,method=geometric-cf
#   2. env=FetchPush,method=uniform,method=per,method=her,method=her+per,method=semantic-per,method=vlm-rb,method=oracle-cf,method=geometric-cf
#   3. env=FetchPickAndPlace,method=uniform,method=per,method=her,method=her+per,method=semantic-per,method=vlm-rb,method=oracle-cf,method=geometric-cf
#   FIG1_ONLY=env=FetchSlide,method=uniform,method=per,method=her,method=her+per,method=semantic-per,method=vlm-rb,method=oracle-cf,method=geometric-cf BUDGET=570 bash benchmarks/gpu_session.sh fig1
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
# MuJoCo Warp stepped FetchPush 10.3x faster than MJX-JAX at batch 1,536 on an H200 (2026-12-24,
# benchmarks/results/h200_2026-12-24/) and trained this file's pack 2.5x faster per round; kept at
# mjx here until a whole learning run on warp (gpu_session.sh pushwarp) shows it learns as MJX does
# (a changed backend is another config hash: the cells would train afresh).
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
