"""Who answers a VLM query and at what cost: the provider interface and the VLM-backed provider,
the Anthropic and OpenAI-compatible backends, the rule-based and privileged stand-ins (geometric,
oracle), the disk cache and record/replay cassettes, prices and the cost guard, secret redaction,
and :func:`~mjx_vcf.vlm.providers.factory.make_provider`, which builds one by name."""
