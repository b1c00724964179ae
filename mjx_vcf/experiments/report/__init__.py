"""A grid's report, rebuilt from stored numbers only: statistics, tables, figures, the comparison with
the paper, the VLM probe's Table 1 and RESULTS.md."""
