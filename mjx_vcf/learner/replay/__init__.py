"""Replay: the episode ring buffer, HER relabelling and the (prioritised) samplers."""
