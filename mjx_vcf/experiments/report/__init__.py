"""A grid's report, rebuilt from stored numbers only: statistics, tables, figures, the comparison with
the paper and RESULTS.md."""
