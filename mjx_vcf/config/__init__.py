"""Configuration, free of JAX: every field of a run, validated and overridable before anything compiles.

* :mod:`mjx_vcf.config.train`: ``TrainConfig`` (a run), ``SACConfig``, the method presets;
* :mod:`mjx_vcf.config.fields`: what a field is for (its roles), its aliases and its docstring;
* :mod:`mjx_vcf.config.overrides`: dotted overrides (``--set sac.gamma=0.95``), coercion, dict round trips;
* :mod:`mjx_vcf.config.flags`: the ``train`` flags and their help, generated from the fields;
* :mod:`mjx_vcf.config.her`, :mod:`mjx_vcf.config.sampler`: hindsight relabelling and the replay sampler;
* :mod:`mjx_vcf.config.counterfactual`: the counterfactual channel and its verifier;
* :mod:`mjx_vcf.config.vlm`: the ``vlm.*`` settings and the provider names.

Import names from the module that defines them.
"""
