"""The prompt-variant probe (paper Table 1): query a provider on failed Fetch episodes and score it.

``mjx-vcf vlm probe --env FetchPush --variant ACTION --provider anthropic \\
    --model claude-opus-4-7 --episodes 6 --judge-provider anthropic --judge-model claude-opus-4-7``

(or ``python -m mjx_vcf.experiments.probe.vlm_probe ...``, the same arguments). An experiment built on
the VLM layer (:mod:`mjx_vcf.vlm`), not part of it: nothing in training imports it.

It generates failed episodes with the C-MuJoCo backend (a random policy, the scripted controller
with action noise, or any callable policy, e.g. a checkpoint's), localises each, asks for a
``variant`` proposal, optionally has a judge score it, verifies action proposals in a fork of the
env (the verified-CF acceptance test), and prints the Table-1 row: parse rate, plausibility and
goal-progress (mean +- SE, from the judge), teleport-collapse rate. The keyframes sent are saved
as PNGs next to ``results.jsonl`` and ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from envs.tasks import TASKS
from mjx_vcf.config.vlm import PROVIDERS
from mjx_vcf.errors import PREFIX, ConfigError, OneLineParser, UserError, check_output_dir
from mjx_vcf.host.runlog import write_json_atomic, write_text_atomic
from mjx_vcf.vlm.core.keyframes import KeyframeConfig, KeyframeRenderer
from mjx_vcf.vlm.core.metrics import VLMMetrics
from mjx_vcf.vlm.core.types import (
    PROPOSAL_VARIANTS,
    EpisodeRecord,
    VLMResult,
    budget_refused,
    canonical_task,
    raise_if_fatal,
)
from mjx_vcf.vlm.providers.anthropic_backend import MissingAPIKeyError
from mjx_vcf.vlm.providers.factory import make_provider, preflight
from mjx_vcf.vlm.providers.local import GeometricProvider
from mjx_vcf.vlm.providers.pricing import CostGuard
from mjx_vcf.vlm.providers.provider import Provider, QueryConfig
from mjx_vcf.vlm.runtime.worker import heuristic_frame_on

PolicyFn = Callable[[dict[str, np.ndarray], np.random.Generator], np.ndarray]
"""``policy(obs_dict, rng) -> action [4]`` used to generate episodes (e.g. a loaded checkpoint)."""


def random_policy(obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, 4).astype(np.float32)


def collect_failed_episodes(
    env_name: str,
    episodes: int,
    *,
    policy: str | PolicyFn = "random",
    noise: float = 0.3,
    seed: int = 0,
    max_attempts: int | None = None,
    env: Any = None,
) -> list[EpisodeRecord]:
    """Roll out until ``episodes`` failures are collected; each record keeps every step's State.

    ``policy``: ``"random"``, ``"scripted"`` (``envs.scripted`` with Gaussian action noise of std
    ``noise``) or a :data:`PolicyFn`.
    """
    import jax
    import jax.numpy as jnp

    import envs

    env = env or envs.make(env_name, backend="mujoco")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    rng = np.random.default_rng(seed)
    scripted = None
    if policy == "scripted":
        try:
            from envs import scripted as scripted_mod  # type: ignore[attr-defined]
        except ImportError as e:
            raise RuntimeError(f"--policy scripted needs envs/scripted.py ({e}); use --policy random") from e
        scripted = scripted_mod.scripted_policy(canonical_task(env_name))
        scripted_act = jax.jit(scripted.act)
    max_attempts = max_attempts or 20 * episodes
    out: list[EpisodeRecord] = []
    for attempt in range(max_attempts):
        if len(out) >= episodes:
            break
        state = reset(jax.random.key(seed * 100_003 + attempt))
        states, actions = [jax.device_get(state)], []
        carry = scripted.init(state.obs) if scripted is not None else None
        for _ in range(env.max_episode_steps):
            if scripted is not None:
                a, carry = scripted_act(state.obs, carry)
                a = np.clip(np.asarray(a) + rng.normal(0.0, noise, 4), -1, 1).astype(np.float32)
            elif callable(policy):
                a = np.asarray(policy(jax.device_get(state.obs), rng), np.float32)
            else:
                a = random_policy({}, rng)
            state = step(state, jnp.asarray(a))
            states.append(jax.device_get(state))
            actions.append(a)
        if bool(states[-1].info["is_success"]):
            continue
        out.append(
            EpisodeRecord.from_rollout(
                task=env_name,
                obs=[s.obs["observation"] for s in states],
                achieved_goal=[s.obs["achieved_goal"] for s in states],
                desired_goal=states[0].obs["desired_goal"],
                actions=actions,
                episode_id=attempt,
                slot=len(out),
                success=False,
                states=states,
            )
        )
    return out


def verify_actions(env: Any, state: Any, actions: np.ndarray) -> tuple[bool, float]:
    """Run ``actions`` from ``state`` (a fork) and report (sparse reward fired, final distance)."""
    import jax
    import jax.numpy as jnp

    step = _jit_step(env)
    success = False
    for a in np.asarray(actions, np.float32):
        state = step(state, jnp.asarray(a))
        success = success or bool(state.info["is_success"])
    obs = jax.device_get(state.obs)
    return success, float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]))


_STEP_CACHE: dict[int, Any] = {}


def _jit_step(env: Any) -> Any:
    import jax

    if id(env) not in _STEP_CACHE:
        _STEP_CACHE[id(env)] = jax.jit(env.step)
    return _STEP_CACHE[id(env)]


def _mean_se(xs: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(xs, np.float64)
    if a.size == 0:
        return float("nan"), float("nan")
    se = float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else float("nan")
    return float(a.mean()), se


@dataclasses.dataclass(frozen=True)
class ProbeReport:
    """The probe's Table-1 row, per-episode details, and where the artefacts went."""

    row: dict[str, Any]
    episodes: list[dict[str, Any]]
    out_dir: Path

    def format_row(self) -> str:
        r = self.row

        def ms(m: float, s: float) -> str:
            return "n/a" if np.isnan(m) else f"{m:.2f} ± {s:.2f}" if not np.isnan(s) else f"{m:.2f}"

        return (
            f"{r['variant']:<14}{r['provider'] + ':' + r['model']:<36}n={r['n']:<3}"
            f"parse {r['parsed']}/{r['n']}{budget_note(r.get('budget_refused', 0))}  plausibility {ms(r['plausibility_mean'], r['plausibility_se'])}  "
            f"goal-progress {ms(r['goal_progress_mean'], r['goal_progress_se'])}  teleport {r['teleport']}  "
            f"verified {r['verified']}  ${r['cost_usd']:.4f}"
        )


def budget_note(refused: int) -> str:
    """`` (N refused: budget spent)`` beside a parse count, so a spent budget never reads as a
    model that cannot answer; empty when the cost guard refused nothing."""
    return f" ({refused} refused: budget spent)" if refused else ""


def run_probe(
    env_name: str,
    variant: str,
    provider: Provider,
    model: str | None = None,
    episodes: int = 6,
    *,
    judge: Provider | None = None,
    records: Sequence[EpisodeRecord] | None = None,
    policy: str | PolicyFn = "random",
    seed: int = 0,
    out_dir: str | Path = "runs/vlm_probe",
    keyframes: KeyframeConfig = KeyframeConfig(),
    verify: bool = True,
    metrics: VLMMetrics | None = None,
    env: Any = None,
) -> ProbeReport:
    """Probe ``provider`` with ``variant`` on ``episodes`` failed ``env_name`` episodes.

    ``model`` only labels the row (the provider already knows its model); ``records`` skips
    episode generation (they need ``states`` for rendering and verification).
    """
    import envs

    if variant not in PROPOSAL_VARIANTS:
        raise ValueError(f"variant must be one of {PROPOSAL_VARIANTS}")
    env_name = canonical_task(env_name)
    env = env or envs.make(env_name, backend="mujoco")
    recs = (
        list(records)
        if records is not None
        else collect_failed_episodes(env_name, episodes, policy=policy, seed=seed, env=env)
    )
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(out_dir) / f"{env_name}_{variant}_{provider.name}_{stamp}"
    (out / "keyframes").mkdir(parents=True, exist_ok=True)
    metrics = metrics or VLMMetrics()
    heuristic = GeometricProvider(keyframes=keyframes)
    renderer = KeyframeRenderer(keyframes, {env_name: env})
    rows: list[dict[str, Any]] = []
    try:
        for i, rec in enumerate(recs):
            heur = heuristic.localise(rec)
            assert heur.localisation is not None
            loc: VLMResult | None = None
            step = heur.localisation.step
            if variant != "ALL":
                loc = provider.localise(rec)
                raise_if_fatal(loc)  # a rejected key is no model result: stop, one line
                if loc.ok and loc.localisation is not None:
                    step = loc.localisation.step
                    metrics.record_agreement(loc.localisation.frame_index, heuristic_frame_on(loc, heur))
            prop = provider.propose(rec, step, variant)
            jr = None
            if judge is not None and prop.ok and prop.proposal is not None:
                jr = judge.judge(rec, prop.proposal)
            raise_if_fatal(prop, jr)
            for result, source in ((loc, provider), (prop, provider), (jr, judge)):
                if result is not None and source is not None and source.metrics is not metrics:
                    metrics.record(result)  # (a provider sharing ``metrics`` has recorded it already)
            verified: tuple[bool, float] | None = None
            p = prop.proposal
            if (
                verify
                and p is not None
                and p.actions is not None
                and rec.states
                and p.start_step in rec.states
            ):
                verified = verify_actions(env, rec.states[p.start_step], p.actions)
            steps = (
                prop.keyframe_steps or (loc.keyframe_steps if loc is not None else ()) or heur.keyframe_steps
            )
            if steps and rec.states:
                renderer.keyframes(rec, steps).save(out / "keyframes", f"ep{i:02d}_{variant}")
            rows.append(
                {
                    "episode": i,
                    "episode_id": rec.episode_id,
                    "final_distance": float(np.linalg.norm(rec.achieved_goal[-1] - rec.desired_goal)),
                    "heuristic": heur.to_json(),
                    "localisation": None if loc is None else loc.to_json(),
                    "proposal": prop.to_json(),
                    "judgement": None if jr is None else jr.to_json(),
                    "verified_success": None if verified is None else verified[0],
                    "verified_final_distance": None if verified is None else verified[1],
                }
            )
    finally:
        # Closed here, not by mujoco.Renderer.__del__ at exit, which fails once EGL is torn down.
        renderer.close()
        for p in (provider, judge):
            if p is not None:
                p.close()
    row = _summarise(env_name, variant, provider, model, judge, rows, metrics)
    report = ProbeReport(row=row, episodes=rows, out_dir=out)
    # results.jsonl first, summary.json last and each whole or absent: the report takes a directory
    # with a readable summary.json for a finished probe run.
    write_text_atomic(str(out / "results.jsonl"), "".join(json.dumps(r) + "\n" for r in rows))
    write_json_atomic(str(out / "summary.json"), {"row": row, "metrics": metrics.as_dict()})
    return report


def _summarise(
    env_name: str,
    variant: str,
    provider: Provider,
    model: str | None,
    judge: Provider | None,
    rows: list[dict[str, Any]],
    metrics: VLMMetrics,
) -> dict[str, Any]:
    n = len(rows)
    props = [r["proposal"] for r in rows]
    parsed = sum(bool(p["ok"]) for p in props)
    judged = [r["judgement"]["judgement"] for r in rows if r["judgement"] and r["judgement"]["ok"]]
    plaus = _mean_se([j["plausibility"] for j in judged])
    prog = _mean_se([j["goal_progress"] for j in judged])
    dists = [
        p["proposal"]["teleport_distance"]
        for p in props
        if p["ok"] and p["proposal"]["teleport_distance"] is not None
    ]
    collapsed = sum(d < 0.05 for d in dists)
    ver = [r["verified_success"] for r in rows if r["verified_success"] is not None]
    m = metrics.as_dict()
    return {
        "env": env_name,
        "variant": variant,
        "provider": provider.name,
        "model": model or provider.model,
        "judge": None if judge is None else f"{judge.name}:{judge.model}",
        "n": n,
        "parsed": parsed,
        "parse_rate": parsed / n if n else float("nan"),
        "budget_refused": sum(
            budget_refused((r["localisation"], r["proposal"], r["judgement"])) for r in rows
        ),
        "plausibility_mean": plaus[0],
        "plausibility_se": plaus[1],
        "goal_progress_mean": prog[0],
        "goal_progress_se": prog[1],
        "teleport": f"{collapsed}/{len(dists)} ({100 * collapsed / len(dists):.0f}%)" if dists else "n/a",
        "teleport_rate": collapsed / len(dists) if dists else float("nan"),
        "verified": f"{sum(ver)}/{len(ver)}" if ver else "n/a",
        "verified_rate": sum(ver) / len(ver) if ver else float("nan"),
        "keyframe_agreement": m["vlm/keyframe_agreement"],
        "cost_usd": m["vlm/cost_usd"],
        "latency_mean_s": m["vlm/latency_mean_s"],
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = OneLineParser(prog="mjx-vcf vlm probe", description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="FetchPush")
    ap.add_argument("--variant", default="ACTION", choices=PROPOSAL_VARIANTS)
    ap.add_argument("--provider", default="geometric", choices=PROVIDERS)
    ap.add_argument("--model", default=None, help="model id (replay: the recorded model)")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument(
        "--judge-provider", default=None, choices=[p for p in PROVIDERS if p not in ("geometric", "oracle")]
    )
    ap.add_argument("--judge-model", default=None)
    ap.add_argument("--policy", default="random", choices=["random", "scripted"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/vlm_probe")
    ap.add_argument("--keyframes", type=int, default=5)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--description-set", default="paper", choices=["paper", "scene"])
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--cassette", default=None, help="JSONL cassette to replay from or --record to")
    ap.add_argument("--record", action="store_true", help="append live answers to --cassette")
    ap.add_argument("--replay-of", default="anthropic", help="provider the cassette was recorded from")
    ap.add_argument("--base-url", default=None, help="API / local server base URL")
    ap.add_argument("--budget", type=float, default=2.0, help="run budget in USD (all paid calls)")
    ap.add_argument("--per-call-cap", type=float, default=0.05)
    ap.add_argument("--no-verify", action="store_true")
    args = ap.parse_args(argv)
    # User errors are raised as UserError (one line, exit 2 through mjx_vcf.cli.main), all before
    # any env is built or any call is made.
    if args.env not in TASKS:
        raise UserError(f"--env {args.env!r} unknown; valid: {', '.join(TASKS)}")
    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    for flag, value in (("--budget", args.budget), ("--per-call-cap", args.per_call_cap)):
        if not math.isfinite(value) or value < 0:
            raise UserError(f"{flag} must be a finite number >= 0 (USD), got {value}")
    check_output_dir(args.out, "--out")

    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        kf = KeyframeConfig(num_keyframes=args.keyframes, width=args.size, height=args.size)
        guard = CostGuard(args.per_call_cap, args.budget)
    except ValueError as e:
        raise UserError(str(e)) from None
    query = QueryConfig(keyframes=kf, description_set=args.description_set)
    metrics = VLMMetrics()
    common = {
        "query": query,
        "metrics": None,
        "cache_dir": args.cache_dir,
        "guard": guard,
        "base_url": args.base_url,
    }
    try:
        provider = make_provider(
            args.provider,
            args.model,
            cassette=args.cassette,
            record=args.record,
            replay_of=args.replay_of,
            **common,
        )
        judge = None
        if args.judge_provider is not None:
            judge = make_provider(args.judge_provider, args.judge_model, **common)
    except (MissingAPIKeyError, ValueError) as e:
        raise UserError(str(e)) from None
    for p in (provider, judge):
        if p is not None:
            preflight(p)  # a rejected key or unknown model: one line, before any episode is rendered
    report = run_probe(
        args.env,
        args.variant,
        provider,
        args.model,
        args.episodes,
        judge=judge,
        policy=args.policy,
        seed=args.seed,
        out_dir=args.out,
        keyframes=kf,
        verify=not args.no_verify,
        metrics=metrics,
    )
    print(report.format_row())
    print(f"keyframes, results.jsonl and summary.json in {report.out_dir}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    # User errors and Ctrl-C as one line, as ``mjx-vcf vlm probe`` prints them (exit 2 / 130),
    # handled here: the CLI imports this module, so this module does not import the CLI.
    try:
        status = main(sys.argv[1:])
    except (UserError, ConfigError) as e:
        print(f"{PREFIX}{e}", file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        print("mjx-vcf: interrupted", file=sys.stderr, flush=True)
        status = 130
    raise SystemExit(status)
