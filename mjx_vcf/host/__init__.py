"""The host side of training: the loop that runs the jitted program in chunks
(:mod:`~mjx_vcf.host.trainer`), checkpoints, run logs, the compilation cache, policy videos and the host
half of the VLM channel. Nothing here is traced."""
