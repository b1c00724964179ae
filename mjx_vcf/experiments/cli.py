"""``mjx-vcf grid`` and ``mjx-vcf report``: their flags, and the commands that run a grid spec
and rebuild a grid's report.

Registered by :mod:`mjx_vcf.cli` through :func:`add`. Importing this module loads neither JAX nor
the trainer: :func:`cmd_grid` imports the runner when a grid actually runs, so ``--help`` and
``mjx-vcf report`` stay free of them.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

from mjx_vcf.errors import UserError, check_output_dir, check_seconds, make_output_dir, parse_set
from mjx_vcf.experiments.grid.cluster import (
    LAUNCHERS,
    STORAGE_MODES,
    RaySettings,
    check_settings,
    require_ray,
)
from mjx_vcf.experiments.grid.spec import load_spec
from mjx_vcf.experiments.grid.workers import die_with_parent
from mjx_vcf.experiments.report.report import build_report
from mjx_vcf.host import compile_cache


def cmd_grid(args: argparse.Namespace) -> int:
    vlm = {
        "provider": args.vlm_provider,
        "model": args.vlm_model,
        "base_url": args.vlm_base_url,
        "cassette_dir": args.vlm_cassette_dir,
    }
    die_with_parent()  # a --jobs worker: never outlive the grid that launched it
    spec = load_spec(args.spec, vlm=vlm, overrides=parse_set(args.set or []))
    out_dir = args.out or os.path.join("results", spec.name)
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    for flag, value in (("--time-limit", args.time_limit), ("--stop-after", args.stop_after)):
        check_seconds(value, flag)
    if args.deadline is not None and not math.isfinite(args.deadline):
        raise UserError(f"--deadline must be a finite time, got {args.deadline}")
    ray_settings = _ray_settings(args)
    # Created now (a dry run only checks): a place no check foresees (/proc) fails as one line.
    (check_output_dir if args.dry_run else make_output_dir)(out_dir, "--out")
    # The persistent compilation cache of this process, before anything compiles; the workers
    # share it.
    cache = compile_cache.enable(args.compile_cache)
    # What every parallel worker repeats (the cell selection and --out are added per worker).
    worker_args = [args.spec]
    for flag, value in (
        ("--vlm-provider", args.vlm_provider),
        ("--vlm-model", args.vlm_model),
        ("--vlm-base-url", args.vlm_base_url),
        ("--vlm-cassette-dir", args.vlm_cassette_dir),
        ("--compile-cache", cache or "none"),
    ):
        if value:
            worker_args += [flag, value]
    for item in args.set or []:
        worker_args += ["--set", item]
    deadline = args.deadline if args.time_limit is None else time.time() + args.time_limit
    if deadline is not None:  # one absolute deadline for the whole grid, workers included
        worker_args += ["--deadline", repr(deadline)]
    # The runner brings the trainer and JAX, so it is imported only here, when a grid runs.
    from mjx_vcf.experiments.grid.runner import run_grid

    status = run_grid(
        spec,
        out_dir,
        only=args.only or (),
        dry_run=args.dry_run,
        shard_spec=args.shard,
        stop_after=args.stop_after,
        quiet=args.quiet,
        jobs=args.jobs,
        worker_args=worker_args,
        pack=args.pack,
        deadline=deadline,
        ray_settings=ray_settings,
    )
    # The report is built here, not by the runner: the report reads the grid's files and never
    # the other way round (experiments.report sits above experiments.grid).
    if not args.no_report and not args.dry_run:
        paths = build_report(out_dir)
        print(f"[grid] report: {paths['results_md']}", flush=True)
    return status


def _ray_settings(args: argparse.Namespace) -> RaySettings | None:
    """The --launcher ray settings (None for the local pool), checked before anything starts."""
    ray_flags = [
        f
        for f in ("address", "gpus_per_unit", "storage", "scratch", "retries")
        if getattr(args, f) is not None
    ]
    if args.launcher == "local":
        if ray_flags:
            flags = ", ".join("--" + f.replace("_", "-") for f in ray_flags)
            raise UserError(f"{flags} only apply with --launcher ray")
        return None
    if args.jobs != 1:
        raise UserError(
            "--jobs is the local pool's; with --launcher ray, Ray runs as many units as fit (--gpus-per-unit)"
        )
    settings = RaySettings(
        address=args.address,
        gpus_per_unit=args.gpus_per_unit,
        storage=args.storage or "auto",
        scratch=args.scratch,
        retries=3 if args.retries is None else args.retries,
    )
    check_settings(settings)
    if not args.dry_run:
        require_ray()
    return settings


def _add_grid(subparsers: Any) -> None:
    g = subparsers.add_parser(
        "grid",
        help="run every (method, env) cell of a grid YAML (skip done, resume partial), then report",
        description="Run an experiments/*.yaml grid: one Trainer run per (method, env) cell, seeds "
        "vmapped inside it. Finished cells are skipped, interrupted ones resume from their checkpoints.",
    )
    g.add_argument("spec", help="grid YAML, e.g. experiments/fig1.yaml")
    g.add_argument("--out", help="output directory (default results/<grid name>)")
    g.add_argument(
        "--only",
        action="append",
        metavar="KEY=VALUE,...",
        help="e.g. method=her,env=FetchSlide; id=ENV/LABEL names one cell",
    )
    g.add_argument("--dry-run", action="store_true", help="list the cells and their status; train nothing")
    g.add_argument("--vlm-provider", help="anthropic | openai-compatible | replay | geometric | oracle")
    g.add_argument("--vlm-model", help="model id for the VLM cells")
    g.add_argument("--vlm-base-url", help="openai-compatible server URL")
    g.add_argument("--vlm-cassette-dir", help="recorded answers for --vlm-provider replay")
    g.add_argument("--set", action="append", metavar="KEY=VALUE", help="trainer override for every cell")
    g.add_argument("--shard", metavar="I/N", help="run only shard I of N (balanced by horizon)")
    g.add_argument("--stop-after", type=float, metavar="SECONDS", help="start no new cell after this long")
    g.add_argument(
        "--time-limit",
        type=float,
        metavar="SECONDS",
        help="stop training this long after the start: running cells checkpoint at their last round "
        "boundary that fits and stay partial (the next invocation resumes them); for time-limited machines",
    )
    g.add_argument("--deadline", type=float, help=argparse.SUPPRESS)  # --time-limit, as passed to workers
    g.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="K",
        help="train up to K cells at once, one worker process each (overlaps compiles; shares the GPU)",
    )
    g.add_argument(
        "--pack",
        action="store_true",
        help="train each env's cells as one packed program (physics compiled once, stepped as one batch; "
        "the cells' seeds one vmapped learner with one update scan; cell-by-cell numbers up to float32 rounding drift)",
    )
    g.add_argument(
        "--launcher",
        choices=LAUNCHERS,
        default="local",
        help="local: this machine's worker pool (default); ray: one Ray task per unit on a Ray cluster "
        "(pip install 'mjx-vcf[ray]'; docs/cluster.md)",
    )
    g.add_argument(
        "--address",
        metavar="auto|HOST:PORT",
        help="--launcher ray: the cluster to join (default: start Ray on this machine for the grid)",
    )
    g.add_argument(
        "--gpus-per-unit",
        type=float,
        metavar="G",
        help="--launcher ray: GPUs per cell or pack (default 1, or 0 on a cluster without GPUs; 0.5: two "
        "units share a GPU; 2: a unit gets two GPUs of one node)",
    )
    g.add_argument(
        "--storage",
        choices=STORAGE_MODES,
        help="--launcher ray: auto (default): units write into --out where their node sees it, else return "
        "their files; shared: every node must see --out; copy: every unit returns its files",
    )
    g.add_argument(
        "--scratch",
        metavar="DIR",
        help="--launcher ray: node-local folder for units whose node does not see --out (default <tmp>/mjx-vcf-grid)",
    )
    g.add_argument(
        "--retries",
        type=int,
        metavar="N",
        help="--launcher ray: start a unit again up to N times when its worker or node dies (default 3)",
    )
    g.add_argument(
        "--compile-cache",
        metavar="DIR",
        help="persistent XLA compilation cache, shared by the workers (default as for train; 'none': off)",
    )
    g.add_argument("--quiet", action="store_true", help="no per-chunk trainer progress lines")
    g.add_argument("--no-report", action="store_true", help="skip the report at the end")
    g.set_defaults(func=cmd_grid)


def cmd_report(args: argparse.Namespace) -> int:
    paths = build_report(
        args.out_dir, probe_dirs=args.probes, contrast=args.contrast, reference_path=args.reference
    )
    for key, value in paths.items():
        print(f"{key}: {', '.join(value) if isinstance(value, list) else value}")
    return 0


def _add_report(subparsers: Any) -> None:
    r = subparsers.add_parser(
        "report",
        help="rebuild a grid's tables, Figure 1, learning curves, Table 1 and RESULTS.md (no training)",
    )
    r.add_argument("out_dir", help="a grid output directory, e.g. results/fig1")
    r.add_argument("--probes", action="append", metavar="DIR", help="VLM probe output dir(s) for Table 1")
    r.add_argument("--contrast", nargs=2, metavar=("ROW_A", "ROW_B"), help="Table-1 rows for Fisher's test")
    r.add_argument("--reference", help="paper reference YAML (default: the grid's)")
    r.set_defaults(func=cmd_report)


def add(subparsers: Any) -> None:
    """Register ``mjx-vcf grid`` and ``mjx-vcf report`` (called from mjx_vcf.cli's _EXTRA_COMMANDS)."""
    _add_grid(subparsers)
    _add_report(subparsers)
