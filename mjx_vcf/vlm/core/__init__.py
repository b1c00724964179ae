"""What a VLM is asked and what comes back, whoever answers: host-side types (episode records,
results, failure kinds), keyframes, prompt templates, answer schemas and the parser, queries and
raw answers, and the per-run metrics over results."""
