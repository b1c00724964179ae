"""The on-device credit-assignment channels: failure localisation and counterfactual proposals
(:mod:`~mjx_vcf.channels.geometric`, :mod:`~mjx_vcf.channels.counterfactual`), the batched verifier
that rolls proposals out on forked simulator states (:mod:`~mjx_vcf.channels.verifier`), and the
device half of the VLM channel (:mod:`~mjx_vcf.channels.vlm_device`: the failed episodes handed to
the host, the host's answers written through the same counterfactual rules)."""
