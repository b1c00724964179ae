"""``mjx-vcf`` command line: demo, train, eval, rollout, grid, report and vlm probe.

User errors (bad flags, unknown names, invalid values, missing run directories, a run directory
another live process is writing, a checkpoint of another config) print one line
``mjx-vcf: error: ...`` and exit with status 2 — no traceback, and before any compilation. A run
stopped by non-finite values (``TrainingDiverged``) prints one line and exits with status 3; one
stopped by its storage (full, read-only) prints one line and exits with status 1; a grid stopped
by SIGTERM prints one line and exits with status 143.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import sys
from collections.abc import Callable
from typing import Any

from mjx_vcf.config import flags
from mjx_vcf.config.fields import field_docs, fields_with_role
from mjx_vcf.config.overrides import apply_overrides, canonical_path
from mjx_vcf.config.train import TrainConfig
from mjx_vcf.errors import (
    PREFIX,
    ConfigError,
    OneLineParser,
    Terminated,
    UserError,
    check_output_dir,
    parse_set,
    storage_problem,
)
from mjx_vcf.host import compile_cache, runlock
from mjx_vcf.host.runlog import clear_logs, write_text_atomic

RESUME_MAY_CHANGE = fields_with_role(TrainConfig, "resume_may_change")
"""Fields a ``--resume`` may change: the horizon (extended only) and fields that change how a run
is logged, kept or placed, never what it computes (the grid's unhashed fields, plus the horizon)."""


def _flag_overrides(args: argparse.Namespace) -> dict[str, tuple[str, Any]]:
    """``{config field: (the flag as typed, value)}`` of every train flag and ``--set`` given
    (aliases such as ``her.n_sampled_goal`` under their field's name)."""
    out = flags.given(args)
    for key, value in parse_set(args.set or []).items():
        field = canonical_path(TrainConfig, key)
        out.pop(field, None)
        out[field] = (f"--set {key}={value}", value)
    return out


def _train_config(args: argparse.Namespace) -> TrainConfig:
    """The run's config: its method's preset (``--method``, default her), then every other flag."""
    overrides = {field: value for field, (_, value) in _flag_overrides(args).items()}
    method = overrides.pop("method", "her")
    return TrainConfig.for_method(method, **overrides).validate()


def _field(config: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def _resume_config(args: argparse.Namespace, saved: TrainConfig) -> TrainConfig:
    """The saved config with the flags given beside ``--resume`` applied where that is safe
    (:data:`RESUME_MAY_CHANGE`); any flag that would change what the run computes is refused by
    name (it used to be ignored in silence). A flag repeating the saved value is fine."""
    run_dir = args.resume
    if args.overwrite:
        raise UserError("--overwrite and --resume exclude each other (--overwrite starts the run afresh)")
    given = _flag_overrides(args)
    out = given.pop("out_dir", None)
    if out is not None and os.path.abspath(out[1]) != os.path.abspath(run_dir):
        raise UserError(f"{out[0]} {out[1]} with --resume {run_dir}: a resumed run stays in its directory")
    method = given.pop("method", None)
    if method is not None and method[1] != saved.method:
        raise UserError(f"{method[0]} {method[1]}: --resume {run_dir} continues its {saved.method!r} run")
    config = apply_overrides(saved, {k: v for k, (_, v) in given.items()})
    changed = [k for k in given if _field(config, k) != _field(saved, k)]
    refused = [given[k][0] for k in changed if k not in RESUME_MAY_CHANGE]
    if refused:
        raise UserError(
            f"{', '.join(refused)}: --resume {run_dir} continues the run with its saved config, and "
            f"{'these change' if len(refused) > 1 else 'this changes'} what it computes; start a new "
            f"run with --out instead (a resume may change only {', '.join(RESUME_MAY_CHANGE)})"
        )
    if config.total_steps < saved.total_steps:
        raise UserError(
            f"{given['total_steps'][0]} {config.total_steps}: --resume {run_dir} can extend the run's "
            f"{saved.total_steps:,} env steps/seed, not shorten them"
        )
    return config.validate()


def _claim_run_dir(run_dir: str, overwrite: bool, clear: bool = True) -> None:
    """Make ``run_dir`` (locked by this process) safe to start a fresh run in; ``clear=False``
    only checks, before the lock file is created (a refused directory stays as it was).

    A fresh run appends to ``metrics.jsonl``/``eval.csv`` and leaves older checkpoints in place
    (which would then win at ``eval`` and ``--resume``), so a directory that already holds files is
    refused: its run is resumed with ``--resume``, replaced with ``--overwrite`` (which deletes
    only what a run writes: config, logs, checkpoints), or another directory is chosen."""
    from mjx_vcf.host import checkpoint

    entries = (
        sorted(e for e in os.listdir(run_dir) if e != runlock.LOCK_FILE) if os.path.isdir(run_dir) else []
    )
    if not entries or (overwrite and not clear):
        return
    if not overwrite:
        held = "a run" if "config.json" in entries else f"{len(entries)} file(s)"
        listed = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        resume = f"resume it with `mjx-vcf train --resume {run_dir}`, " if "config.json" in entries else ""
        raise UserError(
            f"--out {run_dir} already holds {held} ({listed}); {resume}pass --overwrite to replace it, "
            "or choose another --out"
        )
    clear_logs(run_dir)
    if os.path.exists(os.path.join(run_dir, "config.json")):
        os.remove(os.path.join(run_dir, "config.json"))
    shutil.rmtree(os.path.join(run_dir, checkpoint.CHECKPOINT_DIR), ignore_errors=True)


def _say_platform(trainer: Any, cache: str | None) -> None:
    """One stdout line before a run compiles: the JAX platform and physics backend it got. A GPU host
    whose pip installed CPU-only JAX would otherwise train on its CPU without a word."""
    import jax  # only once a run is built: the CLI's error paths stay JAX-free

    platform, devices = jax.default_backend(), jax.devices()
    line = (
        f"[train] JAX platform {platform} ({len(devices)} x {devices[0].device_kind}), "
        f"physics backend {trainer.program.env.config.backend}, compilation cache {cache or 'off'}"
    )
    if platform == "cpu" and os.path.exists("/proc/driver/nvidia/version"):
        line += '; this host has an NVIDIA driver but JAX is CPU-only: pip install -e ".[cuda]"'
    print(line, flush=True)


def _trainer(config: TrainConfig, run_dir: str, args: argparse.Namespace) -> Any:
    """The run's Trainer. JAX is first imported here, after the config and the run directory have
    passed their checks, so that a user error never waits for it; the persistent compilation cache
    is on before anything compiles."""
    from mjx_vcf.host.trainer import Trainer

    cache = compile_cache.enable(args.compile_cache)
    trainer = Trainer(config, run_dir)
    _say_platform(trainer, cache)
    return trainer


def _resume(args: argparse.Namespace) -> dict[str, Any]:
    """``train --resume``: the run continued with its saved config, under its directory's lock
    (taken before anything is written: an extended horizon rewrites config.json)."""
    run_dir = args.resume
    path, saved = _read_run_config(run_dir, "--resume")
    try:
        stored = TrainConfig.from_dict(saved)
    except ConfigError as e:
        raise UserError(f"--resume {run_dir}: config.json: {e}") from None
    config = _resume_config(args, stored)
    with runlock.holding([run_dir], "--resume"):
        _refuse_foreign(run_dir, config)  # before the run's config.json changes
        trainer = _trainer(config, run_dir, args)
        if config.total_steps != stored.total_steps:  # the extended horizon is the run's from now on
            write_text_atomic(path, dataclasses.replace(stored, total_steps=config.total_steps).to_json())
        args.run_dir = run_dir  # for main's Ctrl-C line
        return trainer.run(resume=True)


def _fresh(config: TrainConfig, args: argparse.Namespace, banner: str = "") -> dict[str, Any]:
    """A fresh run (``train`` without ``--resume``, ``demo``) in ``config.out_dir``: a live writer
    or an earlier run there is refused before anything is created, and the directory is checked
    again once locked (``--overwrite`` deletes only under the lock)."""
    run_dir = config.out_dir
    check_output_dir(run_dir, "--out")
    pid = runlock.holder(run_dir)
    if pid is not None:  # a live writer is named before the directory's content is judged
        raise runlock.RunBusy(run_dir, pid or None, "--out")
    _claim_run_dir(run_dir, args.overwrite, clear=False)
    from mjx_vcf.host.trainer import refuse_impossible_sizes

    refuse_impossible_sizes((config,))  # before the lock file: a refused size creates nothing
    with runlock.holding([run_dir], "--out"):
        _claim_run_dir(run_dir, args.overwrite)  # again under the lock: a writer may have come between
        if banner:  # once the directory is the run's: a refusal prints only its one line
            print(banner, flush=True)
        args.run_dir = run_dir  # for main's Ctrl-C line
        return _trainer(config, run_dir, args).run(resume=False)


def cmd_train(args: argparse.Namespace) -> int:
    summary = _resume(args) if args.resume else _fresh(_train_config(args), args)
    print(json.dumps(summary, indent=2))
    return 0


DEMO = {
    "env": "FetchReach",
    "total_steps": 20_000,
    "num_envs": 16,
    "eval_every": 2_000,
    "checkpoint_every": 10_000,
    "out_dir": "runs/demo",
}
"""The embedded default job of ``mjx-vcf demo``: SAC+HER on FetchReach, seeds 42/123/999 in one
program, 20k env steps per seed (on an H200 all three seeds reached 1.00 eval success by 14.4k)."""


def cmd_demo(args: argparse.Namespace) -> int:
    overrides = dict(DEMO)
    if args.out:
        overrides["out_dir"] = args.out
    if args.backend:
        overrides["backend"] = args.backend
    config = TrainConfig.for_method("her", **overrides).validate()
    banner = f"[demo] SAC+HER on {config.env}, seeds {list(config.seeds)}, {config.total_steps:,} steps/seed -> {config.out_dir}"
    summary = _fresh(config, args, banner)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_vlm(args: argparse.Namespace) -> int:
    from mjx_vcf.experiments.probe import vlm_probe

    return int(vlm_probe.main(args.args) or 0)


def _read_run_config(run_dir: str, flag: str = "") -> tuple[str, dict[str, Any]]:
    """(path, parsed dict) of a run directory's ``config.json``; a UserError when it is not a run
    directory or the file is unreadable, damaged or not a JSON object."""
    where = f"{flag} {run_dir}" if flag else run_dir
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise UserError(f"{where}: no config.json there (not a run directory)")
    try:
        with open(path) as f:
            saved = json.load(f)
    except (OSError, ValueError) as e:
        raise UserError(f"{where}: config.json is unreadable ({e})") from None
    if not isinstance(saved, dict):
        raise UserError(f"{where}: config.json is not a run config (a JSON {type(saved).__name__})")
    return path, saved


def _load_run(run_dir: str) -> TrainConfig:
    try:
        return TrainConfig.from_dict(_read_run_config(run_dir)[1]).validate()
    except ConfigError as e:
        raise UserError(f"{run_dir}: config.json: {e}") from None


def _refuse_foreign(run_dir: str, config: TrainConfig) -> None:
    """One line (a ForeignCheckpoint) if ``run_dir`` holds a checkpoint of another config than
    ``config``; before anything is built, so that nothing is printed or written first."""
    from mjx_vcf.host import checkpoint
    from mjx_vcf.host.trainer import CHECKPOINT_MAY_DIFFER

    checkpoint.refuse_foreign(run_dir, config.to_dict(), CHECKPOINT_MAY_DIFFER)


def _restore(run_dir: str, check: Callable[[Any], None] | None = None):
    """(config, program, states, progress, jax) of a run's newest checkpoint (``states``: the
    run's own, not the program's tuple of one); ``check(program)`` runs before anything is
    compiled or restored (argument checks that need the env)."""
    import jax

    from mjx_vcf.host import checkpoint
    from mjx_vcf.program.program import Program

    config = _load_run(run_dir)
    _refuse_foreign(run_dir, config)
    program = Program((config,))
    if check is not None:
        check(program)
    (states,), progress = program.init_states(program.seed_keys())
    try:
        step, tree, meta = checkpoint.restore_latest(
            run_dir, checkpoint.abstract({"states": states, "progress": progress})
        )
    except checkpoint.NoCheckpointError as e:
        raise UserError(str(e)) from None
    return config, program, tree["states"], tree["progress"], jax


def cmd_eval(args: argparse.Namespace) -> int:
    import numpy as np

    config, program, states, progress, jax = _restore(args.run_dir)
    keys = jax.numpy.stack(
        [jax.random.fold_in(jax.random.PRNGKey(s + 7_777_777), args.seed_offset) for s in config.seeds]
    )
    ((success, returns),) = program.evaluate((states,), (keys,), args.episodes)
    out = {
        "run_dir": args.run_dir,
        "env_steps_per_seed": int(progress.env_steps),
        "episodes_per_seed": args.episodes,
        "seeds": list(config.seeds),
        "success_rate": [float(v) for v in np.asarray(success)],
        "mean_success": float(np.mean(np.asarray(success))),
        "mean_return": [float(v) for v in np.asarray(returns)],
    }
    print(json.dumps(out, indent=2))
    return 0


def cmd_rollout(args: argparse.Namespace) -> int:
    from mjx_vcf.host.rollout import camera_names, render_policy_episode, video_problem

    problem = video_problem(args.video)
    if problem:
        raise UserError(f"--video: {problem}")
    if args.size < 16:
        raise UserError(f"--size must be >= 16 pixels, got {args.size}")
    check_output_dir(os.path.dirname(os.path.abspath(args.video)), "--video")

    def check_camera(program: Any) -> None:
        if args.camera not in camera_names(program.env):
            raise UserError(
                f"--camera {args.camera!r} unknown; valid: {', '.join(camera_names(program.env))}"
            )

    config, program, states, progress, jax = _restore(args.run_dir, check_camera)
    seed_index = (
        0 if args.seed is None else list(config.seeds).index(args.seed) if args.seed in config.seeds else None
    )
    if seed_index is None:
        raise UserError(f"--seed {args.seed} not among the run's seeds {list(config.seeds)}")
    info = render_policy_episode(
        program.groups[0],
        states,
        seed_index,
        args.video,
        episode_seed=args.episode_seed,
        camera=args.camera,
        size=args.size,
    )
    print(json.dumps(info, indent=2))
    return 0


def _add_compile_cache(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--compile-cache",
        metavar="DIR",
        help="persistent XLA compilation cache: a restarted or resumed run loads its compiled programs "
        "(default $MJX_VCF_COMPILE_CACHE or ~/.cache/mjx-vcf/xla; 'none' turns it off)",
    )


def build_parser() -> argparse.ArgumentParser:
    from mjx_vcf.config.train import METHODS

    parser = OneLineParser(prog="mjx-vcf", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    v = sub.add_parser("vlm", help="VLM tools (probe: the Table-1 style prompt study)")
    v.add_argument("tool", choices=["probe"])
    v.add_argument(
        "args", nargs=argparse.REMAINDER, help="arguments of the tool (see `mjx-vcf vlm probe --help`)"
    )
    v.set_defaults(func=cmd_vlm)

    d = sub.add_parser("demo", help="the embedded default job: SAC+HER on FetchReach, 3 seeds, 20k steps")
    d.add_argument("--out", help=f"{field_docs(TrainConfig)['out_dir']} (default {DEMO['out_dir']})")
    d.add_argument("--backend", help=field_docs(TrainConfig)["backend"])
    d.add_argument("--overwrite", action="store_true", help="replace a run already in the directory")
    _add_compile_cache(d)
    d.set_defaults(func=cmd_demo)

    t = sub.add_parser(
        "train",
        help="train one (env, method) on all its seeds in one program",
        usage="mjx-vcf train [--env ENV] [--method METHOD] [--FIELD VALUE ...] [--set KEY=VALUE ...] "
        "[--out RUN_DIR] [--resume RUN_DIR] [--overwrite]",
        description="Train one (env, method) on all its seeds in one program. Every config field is a "
        "flag (below, defaults of --method her) and a --set KEY=VALUE; --method presets the her, "
        "sampler, localizer and cf fields, and the flags apply on top.",
    )
    notes = {  # what the command line adds to the field docstrings
        "method": f"One of: {', '.join(METHODS)}; flags and --set apply on top of the preset.",
        "seeds": "Comma-separated, e.g. 42,123,999.",
    }
    flags.add_config_flags(t, TrainConfig.for_method("her"), notes)
    t.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue a run from its newest checkpoint, with its saved config (--steps may extend it; "
        f"the flags of {', '.join(RESUME_MAY_CHANGE)} apply; other flags that change the config are "
        "refused)",
    )
    t.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in --out (its config, logs and checkpoints are deleted)",
    )
    t.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override any config field by its dotted name, e.g. sac.gamma=0.95 or her.n_sampled_goal=4 "
        "(Stable-Baselines3's HER spellings n_sampled_goal and goal_selection_strategy are aliases of "
        "her.k and her.strategy)",
    )
    _add_compile_cache(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="re-evaluate a run's newest checkpoint")
    e.add_argument("run_dir")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed-offset", type=int, default=0, dest="seed_offset")
    e.set_defaults(func=cmd_eval)

    r = sub.add_parser("rollout", help="render one policy episode to a GIF or MP4")
    r.add_argument("run_dir")
    r.add_argument("--video", required=True, help="out.gif or out.mp4")
    r.add_argument("--seed", type=int, help="which training seed's policy (default: the first)")
    r.add_argument("--episode-seed", type=int, default=0, dest="episode_seed")
    r.add_argument("--camera", default="table")
    r.add_argument("--size", type=int, default=320)
    r.set_defaults(func=cmd_rollout)

    for extra in _EXTRA_COMMANDS:
        extra(sub)
    return parser


# Other modules (benchmarks, grid, VLM probe) register their subcommands here.
_EXTRA_COMMANDS: list = []


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "episodes", 1) is not None and getattr(args, "episodes", 1) <= 0:
            raise UserError("--episodes must be > 0")
        return args.func(args)
    except (UserError, ConfigError) as e:
        print(f"{PREFIX}{e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Ctrl-C is how a run is stopped: no traceback, just how to continue it. The run keeps its
        # last checkpoint (the interrupted chunk is redone), and 130 is the shell's SIGINT status.
        run_dir = getattr(args, "run_dir", None)
        hint = ""
        if run_dir and os.path.exists(os.path.join(run_dir, "config.json")):
            hint = f"; continue from its last checkpoint with: mjx-vcf train --resume {shlex.quote(run_dir)}"
        elif run_dir:  # stopped while building, before the run existed: there is nothing to resume
            hint = f"; nothing was written to {run_dir} yet: run the same command again"
        print(f"mjx-vcf: interrupted{hint}", file=sys.stderr, flush=True)
        return 130
    except Terminated as e:
        # SIGTERM where a command stops cleanly (a grid stops its workers first): one line, and
        # the shell's status for the signal, as for a Ctrl-C.
        print(f"mjx-vcf: terminated by signal {e.signum}{'; ' + e.hint if e.hint else ''}", file=sys.stderr)
        return 128 + e.signum
    except OSError as e:
        problem = storage_problem(e)
        if problem is None:
            raise
        print(f"{PREFIX}{problem}{_storage_hint(args)}", file=sys.stderr)
        return 1
    except RuntimeError as e:
        # A diverged run (non-finite values) is no bug either: one line, status 3. Only a run that
        # imported the trainer can raise it, so --help and config errors stay free of JAX imports.
        health = sys.modules.get("mjx_vcf.program.health")
        if health is None or not isinstance(e, health.TrainingDiverged):
            raise
        print(f"{PREFIX}training diverged: {e}", file=sys.stderr)
        return 3


def _storage_hint(args: argparse.Namespace) -> str:
    """What a run stopped by its storage keeps, and how to continue it."""
    run_dir = getattr(args, "run_dir", None)
    if run_dir and os.path.exists(os.path.join(run_dir, "config.json")):
        return (
            f"; what was written is kept (the last complete checkpoint included): free space or make "
            f"it writable, then continue with: mjx-vcf train --resume {shlex.quote(run_dir)}"
        )
    if getattr(args, "command", None) == "grid":
        return (
            "; every cell keeps its last complete checkpoint: fix the storage and rerun the same grid command"
        )
    return ""


def _grid_commands(subparsers: Any) -> None:
    """``mjx-vcf grid`` / ``mjx-vcf report``, from :mod:`mjx_vcf.experiments.cli`."""
    from mjx_vcf.experiments.cli import add

    add(subparsers)


_EXTRA_COMMANDS.append(_grid_commands)


if __name__ == "__main__":
    raise SystemExit(main())
