"""What the Ray launcher costs per unit against the local pool, and the Figure-1 grid's projected
wall-clock on K GPUs.

    python benchmarks/ray_overhead.py --out benchmarks/results/ray_overhead_cpu.json

One run trains the same tiny grid (C-MuJoCo backend, a few hundred steps per cell) twice, each in
a fresh output folder and as its own ``mjx-vcf grid`` process: with the local pool
(``--jobs K``) and with ``--launcher ray`` (a Ray instance started by the grid for its lifetime,
K CPUs, so both run K units at once). Both launch the same worker command per unit, so the
difference of their times per unit outside training (``launch_s_per_unit``: training walls swing
with the machine's other load) is the Ray launcher's cost per unit, Ray's start and stop included
(also timed alone, ``ray.init`` + ``ray.shutdown`` in a fresh process). The projection divides
Figure 1's cells over K GPUs from the per-cell GPU times in experiments/fig1_500k.yaml's cost
note (see ``project``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

sys.path.insert(0, ROOT)
from tests.test_grid import TINY as TEST_GRID  # noqa: E402 (the repository's tiny grid, after the path)

TINY = {**TEST_GRID, "name": "ray_overhead", "methods": ["her", "per", "uniform", "her+per"]}
"""tests/test_grid.py's tiny FetchReach grid (C-MuJoCo backend, 400 steps), with four runnable
methods: four units for each launcher."""

FIG1_CELL_MIN = (9.0, 13.1)
"""Minutes of one H200 per Figure-1 cell, alone on the card: 6.5-10.6 min of learning (1.5M env
steps at the measured 2,360-3,840 env-steps/s) plus ~2.5 min of compile and evaluations
(experiments/fig1_500k.yaml's cost note)."""
FIG1_CELLS = 24
"""Figure 1's cells that need no VLM (3 envs x 8 methods); the 6 VLM cells are priced by calls."""


def _grid_wall(spec: str, out: str, launcher_args: list[str]) -> dict:
    cmd = [sys.executable, "-m", "mjx_vcf.cli", "grid", spec, "--out", out, "--no-report", "--quiet"]
    t0 = time.perf_counter()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    proc = subprocess.run([*cmd, *launcher_args], capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(
            f"{' '.join(launcher_args)}: exit {proc.returncode}\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
        )
    runs = []
    for method in TINY["methods"]:
        with open(os.path.join(out, "cells", TINY["envs"][0], method, "grid_runs.json")) as f:
            runs.append(json.load(f)[-1]["wall_s"])
    return {"grid_wall_s": wall, "train_wall_s_per_cell": runs}


def launch_s_per_unit(run: dict, jobs: int) -> float:
    """A launcher's time per unit outside training: the grid's wall-clock on ``jobs`` slots less
    the units' own training walls (each worker's ``Trainer`` construction and run, compile
    included), over the units. Process start, imports and the launcher's own work are what is left.
    Training walls are taken out because on a shared machine they swing with the other load far
    more than the launch costs differ."""
    walls = run["train_wall_s_per_cell"]
    return (run["grid_wall_s"] * jobs - sum(walls)) / len(walls)


def _ray_start_stop_s(cpus: int) -> float:
    code = (
        "import time, ray\nt = time.perf_counter()\n"
        f"ray.init(num_cpus={cpus}, include_dashboard=False, log_to_driver=False, _node_ip_address='127.0.0.1')\nray.shutdown()\n"
        "print(time.perf_counter() - t)"
    )
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return float(out.stdout.strip().splitlines()[-1])


def project(k_gpus: list[int], overhead_s: float) -> list[dict]:
    """Figure 1 on K GPUs, one cell per GPU (``--gpus-per-unit 1``). Assumption: every cell takes
    the single-cell H200 time of FIG1_CELL_MIN on whichever GPU it lands (no contention between
    GPUs, equal cells, so Ray's greedy placement runs ceil(cells / K) waves), plus the measured
    launcher overhead per unit."""
    rows = []
    for k in k_gpus:
        waves = math.ceil(FIG1_CELLS / k)
        lo, hi = (waves * (m * 60 + overhead_s) / 3600 for m in FIG1_CELL_MIN)
        rows.append({"gpus": k, "waves": waves, "wall_h_low": round(lo, 2), "wall_h_high": round(hi, 2)})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "ray_overhead_cpu.json"))
    p.add_argument("--jobs", type=int, default=2, help="units at once, both launchers")
    args = p.parse_args()
    work = tempfile.mkdtemp(prefix="ray_overhead")
    spec = os.path.join(work, "ray_overhead.yaml")
    with open(spec, "w") as f:
        yaml.safe_dump(TINY, f)
    local = _grid_wall(spec, os.path.join(work, "local"), ["--jobs", str(args.jobs)])
    # The grid starts its own Ray instance with every core (units_at_once: the result records both).
    ray_run = _grid_wall(spec, os.path.join(work, "ray"), ["--launcher", "ray"])
    start_stop = _ray_start_stop_s(args.jobs)
    units = len(TINY["methods"])
    for run in (local, ray_run):
        run["launch_s_per_unit"] = launch_s_per_unit(run, args.jobs)
    per_unit = ray_run["launch_s_per_unit"] - local["launch_s_per_unit"]
    import ray

    result = {
        "what": "Ray launcher vs local pool on one tiny grid, same run; Figure-1 projection on K GPUs",
        "date": datetime.date.today().isoformat(),
        "machine": {
            "host": platform.node(),
            "cpu_count": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)),
            "python": platform.python_version(),
            "ray": ray.__version__,
        },
        "grid": {"cells": units, "units": units, "units_at_once": args.jobs, "spec": TINY},
        "local_pool": local,
        "ray": ray_run,
        "ray_start_stop_s": start_stop,
        "ray_overhead_s_per_unit": per_unit,
        "fig1_projection": {
            "assumption": project.__doc__.split("Assumption: ", 1)[1].replace("\n   ", "").strip(),
            "cell_minutes_h200": FIG1_CELL_MIN,
            "cells": FIG1_CELLS,
            "rows": project([1, 2, 4, 8, 12, 24], max(per_unit, 0.0)),
        },
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(
        json.dumps(
            {k: result[k] for k in ("local_pool", "ray", "ray_start_stop_s", "ray_overhead_s_per_unit")}
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
