"""mjx-vcf: SAC+HER, PER, Semantic PER and VLM-verified counterfactual hindsight on JAX/MJX Fetch."""

__version__ = "0.1.0"
