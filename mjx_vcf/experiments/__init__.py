"""Experiment tooling: grid specs and runs, reports, parity against gymnasium-robotics, the VLM probe."""
