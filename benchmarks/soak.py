"""Reliability soak: the CI suite's faults (tests/reliability) at GPU sizes and many times over.

Phases (``--phases``, default all):

* ``kill``: one training run launched again and again on the same run directory (the real CLI,
  ``python -m mjx_vcf train --resume RUN``), each launch SIGKILLed at a random point: at a random
  moment of training, or by the ``MJX_VCF_FAULT`` checkpoint hooks (while orbax writes, after its
  commit, before ``meta.json``'s rename) at a random future checkpoint; then run to the end and
  compared with an uninterrupted run of the same config. Records the work each kill cost (must be
  at most one checkpoint interval), whether the final checkpoint restores, and whether every
  logged number equals the uninterrupted run's (exact on CPU; on GPU XLA's reductions may differ
  in the last bits, so the largest difference is reported instead of asserted).
* ``nan``: NaN and inf into observations, rewards and losses at a random learning step, one
  launch each (exit status 3, the message must name the source and the step); NaN, inf and
  negative priorities into one PER run (must complete, every bad row counted).
* ``vlm``: a verified-CF run with the anthropic provider against the fault-injecting local
  Messages API (tests/reliability/fault_server.py): budget, buffer re-verification, fault counts,
  the sentinel key nowhere on disk. Needs the ``anthropic`` SDK.
* ``buffer``: the trainer's ring + Semantic PER sampler through ``--buffer-writes`` priority
  writes at ``--buffer-episodes`` x 50 leaves (tests/reliability/test_buffer_integrity.py).

Writes ``soak.json`` (and every run directory) under ``--out``; exits 1 if any check failed.

GPU (after ``bash benchmarks/device_prep.sh``, with ``.whl`` and ``.devpkgs`` copied to the host)::

    source benchmarks/device_env.sh && python benchmarks/soak.py --platform gpu --out $OUT/soak \\
        --env FetchPush --num-envs 64 --steps 64000 --checkpoint-every 8000 --kills 8

CPU (minutes; the CI suite is the small version)::

    python benchmarks/soak.py --out /tmp/soak --kills 4 --phases kill,nan,buffer
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# This process and its children share one accelerator: none may grab most of its memory.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("MUJOCO_GL", "egl")

from envs.tasks import TASKS
from tests.reliability.harness import (
    Launch,
    comparable,
    last_logged_step,
    resumed_at,
    rows,
    write_run_config,
)

PHASES = ("kill", "nan", "vlm", "buffer")
KILL_KINDS = ("random", "kill_ckpt_write", "kill_ckpt_commit", "kill_ckpt_meta")


def _config(args: argparse.Namespace, run_dir: Path, method: str = "her", **overrides: Any):
    from mjx_vcf.config.train import TrainConfig

    fields = {
        "env": args.env,
        "backend": args.backend,
        "total_steps": args.steps,
        "num_envs": args.num_envs,
        "warmup_steps": args.warmup,
        "eval_every": args.eval_every,
        "checkpoint_every": args.checkpoint_every,
        "replay_capacity": args.replay_capacity,
        "seeds": tuple(range(1, args.seeds + 1)),
        "eval_episodes": args.eval_episodes,
        "out_dir": str(run_dir),
        "tensorboard": False,
        "progress": False,
        "sac.batch_size": args.batch_size,
    }
    return TrainConfig.for_method(method, **{**fields, **overrides})  # the Trainer validates


def _rounds(config) -> tuple[int, int, int]:
    """(env steps per round, rounds per checkpoint, total rounds) as the Trainer computes them."""
    import math

    per_round = config.num_envs * config.horizon
    per_eval = max(1, round(config.eval_every / per_round))
    per_ckpt = max(1, round(config.checkpoint_every / (per_eval * per_round))) * per_eval
    return per_round, per_ckpt, max(1, math.ceil(config.total_steps / per_round))


def _launch_to_end(run_dir: Path, tag: str, platform: str | None, **env: str) -> tuple[Launch, float]:
    t0 = time.time()
    launch = Launch(run_dir, tag, platform, **env)
    launch.wait(timeout=24 * 3600)
    return launch, time.time() - t0


def phase_kill(args: argparse.Namespace, out: Path, rng: random.Random) -> dict[str, Any]:
    ref_dir, run_dir = out / "kill_reference" / "run", out / "kill" / "run"
    config = _config(args, run_dir)
    per_round, per_ckpt, total = _rounds(config)
    interval = per_round * per_ckpt
    write_run_config(ref_dir, dataclasses.replace(config, out_dir=str(ref_dir)))
    ref, ref_wall = _launch_to_end(ref_dir, "ref", args.platform)
    if ref.proc.returncode != 0:
        return {"ok": False, "error": f"reference run failed: {ref.stderr[-2000:]}"}
    write_run_config(run_dir, config)
    events, logged = [], 0
    for k in range(args.kills):
        restored_round = max((int(p.name) for p in (run_dir / "checkpoints").glob("[0-9]*")), default=0)
        kind = rng.choice(KILL_KINDS)
        env: dict[str, str] = {}
        if kind != "random":
            ahead = rng.randint(1, max(1, (total - restored_round) // per_ckpt - 1))
            at = min(total, (restored_round // per_ckpt + ahead) * per_ckpt)
            env["MJX_VCF_FAULT"] = f"{kind}@{at}"
        launch = Launch(run_dir, f"k{k}", args.platform, **env)
        if kind == "random":
            delay = rng.uniform(0.0, args.random_kill_s)
            killed = launch.kill_when(
                lambda la=launch: last_logged_step(run_dir, la.started) > 0, delay, 24 * 3600
            )
        else:
            killed = launch.wait(timeout=24 * 3600) == -9
        events.append(
            {
                "launch": k,
                "kind": kind,
                "fault": env.get("MJX_VCF_FAULT", ""),
                "killed": killed,
                "resumed_from": resumed_at(launch),
                "lost_by_previous": logged - resumed_at(launch) if k else 0,
            }
        )
        logged = last_logged_step(run_dir)
        if not killed:
            break  # the run finished before the kill landed
    final, final_wall = _launch_to_end(run_dir, "final", args.platform)
    lost = [e["lost_by_previous"] for e in events[1:]] + [logged - resumed_at(final)]
    same = comparable(run_dir) == comparable(ref_dir)
    return {
        "ok": final.proc.returncode == 0 and all(0 <= x <= interval for x in lost) and (same or args.on_gpu),
        "checkpoint_interval_env_steps": interval,
        "kills": events,
        "work_lost_per_kill_env_steps": lost,
        "max_lost_env_steps": max(lost, default=0),
        "final_returncode": final.proc.returncode,
        "logged_numbers_equal_uninterrupted": same,
        "max_eval_success_diff": _max_eval_diff(run_dir, ref_dir),
        "reference_wall_s": ref_wall,
        "final_launch_wall_s": final_wall,
    }


def _max_eval_diff(a: Path, b: Path) -> float:
    import numpy as np

    ea = {r["env_steps"]: r["success_rate"] for r in rows(a, "eval")}
    eb = {r["env_steps"]: r["success_rate"] for r in rows(b, "eval")}
    common = sorted(set(ea) & set(eb))
    if not common:
        return float("nan")
    return float(max(np.max(np.abs(np.subtract(ea[s], eb[s]))) for s in common))


def phase_nan(args: argparse.Namespace, out: Path, rng: random.Random) -> dict[str, Any]:
    results, ok = [], True
    per_round = args.num_envs * TASKS[args.env].max_episode_steps
    first = (args.warmup // per_round + 2) * per_round
    for fault in args.nan_faults.split(","):
        source = fault.split("_", 1)[1]
        step = rng.randrange(first, max(first + per_round, args.steps - per_round), args.num_envs)
        run_dir = out / "nan" / fault
        write_run_config(run_dir, _config(args, run_dir))
        launch, wall = _launch_to_end(run_dir, "run", args.platform, MJX_VCF_FAULT=f"{fault}@{step}")
        name = {"obs": "observation", "loss": "critic_loss"}.get(source, source)
        line = launch.stderr.strip().splitlines()[-1] if launch.stderr.strip() else ""
        passed = launch.proc.returncode == 3 and f"non-finite {name} at env step {step}" in line
        ok &= passed
        results.append(
            {
                "fault": f"{fault}@{step}",
                "ok": passed,
                "exit": launch.proc.returncode,
                "message": line,
                "wall_s": wall,
            }
        )
    run_dir = out / "nan" / "priorities"
    write_run_config(run_dir, _config(args, run_dir, "her+per"))
    steps = sorted(rng.randrange(first, args.steps, args.num_envs) for _ in range(3))
    spec = ",".join(f"{v}_priority@{s}" for v, s in zip(("nan", "inf", "neg"), steps, strict=True))
    launch, wall = _launch_to_end(run_dir, "run", args.platform, MJX_VCF_FAULT=spec)
    rejected = [sum(x) for x in zip(*(r["td_rejected"] for r in rows(run_dir, "train")), strict=True)]
    expected = 3 * round(args.num_envs * 1.0)  # 3 faults x updates per vector step (utd 1)
    passed = launch.proc.returncode == 0 and all(x == expected for x in rejected)
    results.append(
        {"fault": spec, "ok": passed, "exit": launch.proc.returncode, "td_rejected": rejected, "wall_s": wall}
    )
    return {"ok": ok and passed, "runs": results}


def phase_vlm(args: argparse.Namespace, out: Path, rng: random.Random) -> dict[str, Any]:
    try:
        import anthropic  # noqa: F401
    except ImportError:
        return {"ok": True, "skipped": "the anthropic SDK is not installed here"}
    from tests.reliability.fault_server import counterfactuals_accepted, summary, train_through_faulty_api

    key = "sk-ant-api03-SOAK-SENTINEL-" + "".join(rng.choice("abcdef0123456789") for _ in range(24))
    root = out / "vlm"
    run_dir = root / "run"
    config = _config(
        args,
        run_dir,
        "verified-cf",
        total_steps=args.vlm_steps,
        **{
            "vlm.provider": "anthropic",
            "vlm.min_success": 0.0,
            "vlm.budget_usd": args.vlm_budget,
            "vlm.cache_dir": str(root / "cache"),
            "vlm.record_dir": str(root / "cassettes" / "run.jsonl"),
            "cf.forks_per_round": min(4, args.num_envs),
        },
    )
    t0 = time.time()
    run = train_through_faulty_api(config, str(run_dir), key, seed=rng.randrange(2**31), device_faults="")
    last = rows(run_dir, "train")[-1]
    checked, bad = counterfactuals_accepted(run["replay"], run["env"])
    leaked = [str(p) for p in root.rglob("*") if p.is_file() and key.encode() in p.read_bytes()]
    leaked += ["output"] if key in run["output"] else []
    spent = last.get("vlm_cost_spent_usd", 0.0)
    return {
        "ok": not bad
        and not leaked
        and spent <= args.vlm_budget
        and run["summary"]["env_steps_per_seed"] >= args.vlm_steps,
        "server": summary(run["api"]),
        "spent_usd": spent,
        "budget_usd": args.vlm_budget,
        "refused_budget": last.get("vlm_cost_refused_budget", 0.0),
        "failures": {k.rsplit("/", 1)[1]: v for k, v in last.items() if "/failures/" in k},
        "cf_checked": checked,
        "cf_not_accepted": bad,
        "key_found_in": leaked,
        "wall_s": time.time() - t0,
    }


def phase_buffer(args: argparse.Namespace, out: Path, rng: random.Random) -> dict[str, Any]:
    import jax

    from tests.reliability.test_buffer_integrity import T, check_integrity, drive

    rows_per_step = 4096
    steps = max(1, args.buffer_writes // rows_per_step)
    inserts = max(3, -(-3 * args.buffer_episodes // int(0.4 * steps)))  # enough for ~3 ring wraps
    t0 = time.time()
    key = jax.random.key(rng.randrange(2**31))
    state, rejected = drive(key, steps, args.buffer_episodes, T, rows_per_step, inserts)
    jax.block_until_ready(state)
    wall = time.time() - t0
    figures = check_integrity(state, rejected, steps * rows_per_step)
    return {
        "ok": True,
        **figures,
        "leaves": args.buffer_episodes * T,
        "inserts_per_step": inserts,
        "wall_s": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--phases", default=",".join(PHASES))
    ap.add_argument("--platform", default="cpu", help="cpu | gpu (JAX_PLATFORMS of the children)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--env", default="FetchReach")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--steps", type=int, default=4000, help="env steps per seed of the kill/nan runs")
    ap.add_argument("--num-envs", type=int, default=4, dest="num_envs")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=400)
    ap.add_argument("--eval-every", type=int, default=200, dest="eval_every")
    ap.add_argument("--eval-episodes", type=int, default=8, dest="eval_episodes")
    ap.add_argument("--checkpoint-every", type=int, default=800, dest="checkpoint_every")
    ap.add_argument("--replay-capacity", type=int, default=100_000, dest="replay_capacity")
    ap.add_argument("--batch-size", type=int, default=256, dest="batch_size")
    ap.add_argument("--kills", type=int, default=8)
    ap.add_argument(
        "--random-kill-s",
        type=float,
        default=20.0,
        dest="random_kill_s",
        help="a random kill lands up to this long after the launch logs its first chunk",
    )
    ap.add_argument(
        "--nan-faults", default="nan_obs,inf_obs,nan_reward,inf_reward,nan_loss,inf_loss", dest="nan_faults"
    )
    ap.add_argument("--vlm-steps", type=int, default=4000, dest="vlm_steps")
    ap.add_argument("--vlm-budget", type=float, default=1.0, dest="vlm_budget")
    ap.add_argument("--buffer-writes", type=int, default=10_000_000, dest="buffer_writes")
    ap.add_argument("--buffer-episodes", type=int, default=20_000, dest="buffer_episodes")
    args = ap.parse_args(argv)
    args.on_gpu = args.platform == "gpu"
    if args.on_gpu:
        args.platform = None  # children use whatever accelerator the machine has
    phases = [p for p in args.phases.split(",") if p]
    unknown = set(phases) - set(PHASES)
    if unknown:
        ap.error(f"unknown phases {sorted(unknown)}; valid: {', '.join(PHASES)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    from benchmarks.common import machine

    report: dict[str, Any] = {"args": vars(args), "machine": machine(), "phases": {}}
    for name in phases:
        t0 = time.time()
        result = globals()[f"phase_{name}"](args, out, rng)
        result["phase_wall_s"] = time.time() - t0
        report["phases"][name] = result
        print(
            f"[soak] {name}: {'ok' if result['ok'] else 'FAILED'} ({result['phase_wall_s']:.0f}s)", flush=True
        )
        (out / "soak.json").write_text(json.dumps(report, indent=2, default=str))
    ok = all(r["ok"] for r in report["phases"].values())
    print(
        json.dumps(
            {
                k: {
                    kk: v
                    for kk, v in r.items()
                    if kk in ("ok", "max_lost_env_steps", "spent_usd", "priority_writes")
                }
                for k, r in report["phases"].items()
            }
        )
    )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
