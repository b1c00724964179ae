"""The VLM layer: failed episodes in, VLM (or stand-in) answers out, on host threads beside training.

Three subpackages, each importing only from the ones before it (see ``README.md`` here):

* :mod:`mjx_vcf.vlm.core`: what is asked and what comes back: episode records and results,
  keyframes, prompt templates, answer schemas and parsing, queries, metrics;
* :mod:`mjx_vcf.vlm.providers`: who answers and at what cost: the provider interface, the
  Anthropic and OpenAI-compatible backends, the geometric and oracle stand-ins, the disk cache and
  cassettes, pricing and the cost guard, secret redaction, ``make_provider``;
* :mod:`mjx_vcf.vlm.runtime`: how the trainer spends calls: the call gate and the worker pool.

:mod:`mjx_vcf.config.vlm` is a run's ``vlm.*`` config and the provider names, free of JAX so
that config validation needs neither JAX nor a provider SDK.

Nothing here runs inside the jitted training program; the geometric rules it runs on device live
in :mod:`mjx_vcf.channels.geometric`. Import names from the module that defines them.
"""
