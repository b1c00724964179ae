"""The learner: SAC (networks, losses, update), observation normalisation and the replay buffer with
its samplers (uniform, HER, PER, Semantic PER, VLM-RB). Pure JAX functions over frozen states; no env."""
