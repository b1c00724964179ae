"""The parity suite: our Fetch envs against gymnasium-robotics' ``Fetch*-v4`` (``python -m
mjx_vcf.experiments.parity.suite``)."""
