"""How the trainer spends VLM calls: the call gate (failed episodes of a warm policy, within
budget) and the worker pool that runs providers on host threads without blocking training."""
