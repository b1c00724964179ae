"""Start-up to the first training chunk, with an empty compilation cache and again with a warm one.

    python benchmarks/startup_bench.py --env FetchPush --backend mjx --num-envs 512 --out benchmarks/results

Runs the real CLI (``python -m mjx_vcf train``) as a child process twice on one fresh cache
directory: the first start compiles the training and evaluation programs and writes them to the
cache (a fresh machine), the second is a restart of the same run (``--overwrite``) on a machine
that has them. Each launch is timed from the parent (process start to exit) and reads its run's
own events: ``startup_s`` (process start to the first training chunk) and ``compile_s`` (the
training program's compile or cache load). A resume (``--resume``) of the second run is timed
too. The run is short (one evaluation interval), so start-up dominates the wall-clock.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import write_result


def events(run_dir: str) -> dict[str, float]:
    """The last attempt's ``startup_s`` and its summed ``compile_s`` from the run's metrics.jsonl."""
    out: dict[str, float] = {"compile_s": 0.0}
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            row = json.loads(line)
            if row.get("kind") != "event":
                continue
            if row.get("event") in ("start", "resume"):
                out = {"compile_s": 0.0}
            elif row.get("event") == "compiled":
                out["compile_s"] += row["compile_s"]
            elif row.get("event") == "training":
                out["startup_s"] = row["startup_s"]
    return out


def launch(args: argparse.Namespace, run_dir: str, cache: str, extra: list[str]) -> dict[str, float]:
    cmd = [sys.executable, "-m", "mjx_vcf", "train", *extra, "--compile-cache", cache]
    t0 = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    wall = time.time() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return {"process_s": wall, **events(run_dir)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="FetchPush")
    ap.add_argument("--method", default="her")
    ap.add_argument("--backend", default="mjx")
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--seeds", default="42,123,999")
    ap.add_argument("--timeout", type=float, default=900)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    work = tempfile.mkdtemp(prefix="startup_bench_")
    cache, run_dir = os.path.join(work, "cache"), os.path.join(work, "run")
    steps = args.num_envs * 50  # one round: warm-up only, so the chunk after start-up is short
    common = [
        "--env", args.env, "--method", args.method, "--backend", args.backend, "--seeds", args.seeds,
        "--num-envs", str(args.num_envs), "--steps", str(2 * steps), "--eval-every", str(steps),
        "--warmup", str(2 * steps), "--out", run_dir, "--set", "tensorboard=false", "--no-progress",
    ]  # fmt: skip
    try:
        rows = {"fresh_cache": launch(args, run_dir, cache, common)}
        print(f"[startup] fresh cache: {rows['fresh_cache']}", flush=True)
        rows["warm_cache"] = launch(args, run_dir, cache, [*common, "--overwrite"])
        print(f"[startup] warm cache:  {rows['warm_cache']}", flush=True)
        rows["resume_warm"] = launch(args, run_dir, cache, ["--resume", run_dir, "--steps", str(3 * steps)])
        print(f"[startup] resume:      {rows['resume_warm']}", flush=True)
        entries = sum(len(files) for _, _, files in os.walk(cache))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    write_result(
        args.out,
        f"startup_{args.env.lower()}_{args.backend}_n{args.num_envs}",
        {"args": vars(args), "cache_entries": entries, **rows},
    )


if __name__ == "__main__":
    main()
