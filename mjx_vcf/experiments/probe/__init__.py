"""The prompt-variant probe of the paper's Table 1: a provider queried on failed Fetch episodes and
scored (:mod:`~mjx_vcf.experiments.probe.vlm_probe`); the report pools its runs into Table 1 rows
(:mod:`mjx_vcf.experiments.report.table1`)."""
