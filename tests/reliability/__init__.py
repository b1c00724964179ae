"""Reliability suite: kills, corrupted checkpoints, non-finite values, VLM faults, bad input."""
