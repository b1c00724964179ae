"""The prompt-variant probe of the paper's Table 1: a provider queried on failed Fetch episodes, scored,
and the runs pooled into Table 1 rows."""
