# The paper's reported numbers that RESULTS.md puts beside ours (mjx_vcf.experiments.report.paper.compare_reference).
# Source: the paper ("VLM-Verified Counterfactual Hindsight for Sparse-Reward
# Manipulation"). `wording` quotes the paper; `horizon` is the training budget the paper states for
# that number (Figure 1's caption: Uniform and PER at 3M, HER at 250k, vlm_cf and verified_cf at
# 500k, Oracle-CF at 250k (Push and Slide) or 1M (PickAndPlace)). `success` is the final
# evaluation success rate, mean over the paper's 3 seeds (42, 123, 999). An entry with `envs`
# is an average over those envs' cell means.
source: "paper.md, Main findings (i) and §4.1 Finding 2; horizons from Figure 1's caption"
results:
  - id: her-slide-250k
    method: her
    env: FetchSlide
    horizon: 250000
    success: 0.18
    seeds: 3
    wording: "On FetchSlide, verified-CF reaches mean success 0.617 across three seeds, +0.43 over HER@250k (0.18)"
  - id: per-slide-3m
    method: per
    env: FetchSlide
    horizon: 3000000
    success: 0.10
    seeds: 3
    wording: "and +0.51 over PER@3M (0.10)"
  - id: verified-cf-slide
    method: verified-cf
    env: FetchSlide
    horizon: 500000
    success: 0.617
    seeds: 3
    wording: "On FetchSlide, verified-CF reaches mean success 0.617 across three seeds"
  - id: vlm-cf-slide
    method: vlm-cf
    env: FetchSlide
    horizon: 500000
    success: 0.55
    seeds: 3
    wording: "VLM-CF reaches 0.55."
  - id: verified-cf-3env
    method: verified-cf
    envs: [FetchPush, FetchPickAndPlace, FetchSlide]
    horizon: 500000
    success: 0.61
    seeds: 3
    wording: "Across all three Fetch envs, verified-CF averages 0.61 and VLM-CF averages 0.62; the two are statistically indistinguishable at n=3."
  - id: vlm-cf-3env
    method: vlm-cf
    envs: [FetchPush, FetchPickAndPlace, FetchSlide]
    horizon: 500000
    success: 0.62
    seeds: 3
    wording: "Across all three Fetch envs, verified-CF averages 0.61 and VLM-CF averages 0.62"
# The paper's stated differences between two methods on one env, each at its stated horizon
# (mjx_vcf.experiments.report.paper.compare_difference): `difference` = method@horizon minus
# baseline@baseline_horizon (baseline_horizon defaults to horizon).
differences:
  - id: verified-cf-minus-her-slide
    method: verified-cf
    baseline: her
    env: FetchSlide
    horizon: 500000
    baseline_horizon: 250000
    difference: 0.43
    wording: "On FetchSlide, verified-CF reaches mean success 0.617 across three seeds, +0.43 over HER@250k (0.18)"
  - id: verified-cf-minus-per-slide
    method: verified-cf
    baseline: per
    env: FetchSlide
    horizon: 500000
    baseline_horizon: 3000000
    difference: 0.51
    wording: "and +0.51 over PER@3M (0.10)"
  - id: geometric-cf-minus-her-pickandplace
    method: geometric-cf
    baseline: her
    env: FetchPickAndPlace
    horizon: 250000
    difference: 0.05
    wording: "A hand-designed counterfactual baseline using geometric rules in place of a VLM only improves HER by +0.05 on FetchPickAndPlace at 250k steps."
# Table 1's pivotal teleport-collapse contrast (Appendix D), recomputed by the report from the
# paper's own counts as a check of the stated p-value.
table1_contrast:
  wording: "The pivotal 0/6 vs. 4/4 contrast in Table 1 is decided by a Euclidean predicate, and Fisher's exact test rejects equal proportions at p < 0.005."
  a: {label: "ACHIEVED_GOAL / GPT-4o", counts: [0, 6]}
  b: {label: "ACHIEVED_GOAL / Opus 4.7", counts: [4, 4]}
