"""The on-device credit-assignment channels: failure localisation and counterfactual proposals
(:mod:`~mjx_vcf.channels.geometric`, :mod:`~mjx_vcf.channels.counterfactual`) and the batched verifier
that rolls proposals out on forked simulator states (:mod:`~mjx_vcf.channels.verifier`)."""
