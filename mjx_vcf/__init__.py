"""mjx-vcf: SAC+HER, PER, Semantic PER and VLM-verified counterfactual hindsight on JAX/MJX Fetch."""

__version__ = "0.1.0"

# XLA:CPU's fusion emitters make MJX ~80x slower on CPU; importing envs turns them off before JAX
# starts its CPU backend (envs/xla_cpu.py).
import envs as _envs  # noqa: F401
