"""Grids: a YAML spec of (method, env) cells, its plan, its layout on disk, and the runners (one
process, or worker processes) that train every cell that is not done."""
