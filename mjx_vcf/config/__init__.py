"""Configuration, free of JAX: every field of a run, validated and overridable before anything compiles.

* :mod:`mjx_vcf.config.train`: ``TrainConfig`` (a run), ``SACConfig``, the method presets, overrides;
* :mod:`mjx_vcf.config.her`, :mod:`mjx_vcf.config.sampler`: hindsight relabelling and the replay sampler;
* :mod:`mjx_vcf.config.counterfactual`: the counterfactual channel and its verifier;
* :mod:`mjx_vcf.config.vlm`: the ``vlm.*`` settings and the provider names.

Import names from the module that defines them.
"""
