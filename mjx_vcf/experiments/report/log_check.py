"""What a run's logs must satisfy before the report shows a number from them.

The report reads every number back from files a kill, a full disk or a hand edit can damage: a torn
last line of ``metrics.jsonl`` drops the final evaluation (the cell would report an earlier one as
final), an edited success rate of 5.0 would be printed as 5.00. :func:`log_problems` lists every
such inconsistency; a cell with any is shown as ``damaged`` with the reasons, never averaged.

Checks: every ``metrics.jsonl`` line is a JSON record; evaluation steps are integers, strictly
increasing; every success rate is a finite number in [0, 1], one per seed; and for a finished run
``eval.csv`` holds exactly the evaluations of ``metrics.jsonl`` and its ``summary.json`` agrees with them
(the last evaluation is at its ``env_steps_per_seed``, its ``final_success`` is that evaluation's,
its times are finite and non-negative).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

TOLERANCE = 1e-9
"""How far two copies of one logged success rate may differ (both are float64 round-trips)."""


def _is_rate(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0.0 <= v <= 1.0


def _jsonl_records(path: str) -> tuple[list[dict[str, Any]], list[str]]:
    """Every record of a metrics.jsonl, and a problem per line that is not a JSON object."""
    records, problems = [], []
    with open(path, errors="replace") as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                record = None
            if not isinstance(record, dict):
                problems.append(f"metrics.jsonl line {i} is not a JSON record (torn or edited)")
                continue
            records.append(record)
    return records, problems


def _eval_problems(evals: Sequence[Mapping[str, Any]], n_seeds: int) -> list[str]:
    """Steps integer and strictly increasing, one success rate in [0, 1] per seed."""
    problems, last = [], -1
    for r in evals:
        step, rates = r.get("env_steps"), r.get("success_rate")
        if not isinstance(step, int) or isinstance(step, bool) or step < 0:
            problems.append(f"an evaluation's env_steps is {step!r}, not a step count")
            continue
        if step <= last:
            problems.append(f"evaluation steps not increasing: {step:,} after {last:,}")
        last = max(last, step)
        if not isinstance(rates, list) or len(rates) != n_seeds or not all(map(_is_rate, rates)):
            problems.append(f"success rates at step {step:,} are {rates!r}, not {n_seeds} numbers in [0, 1]")
    return problems


def _csv_problems(path: str, evals: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> list[str]:
    """eval.csv must hold exactly metrics.jsonl's evaluations (same steps, seeds and rates)."""
    if not os.path.exists(path):
        return ["eval.csv is missing"]
    expected = {
        (r["env_steps"], int(s)): float(v)
        for r in evals
        if isinstance(r.get("success_rate"), list)
        for s, v in zip(seeds, r["success_rate"], strict=False)
        if _is_rate(v)
    }
    found: dict[tuple[int, int], float] = {}
    try:
        with open(path, newline="", errors="replace") as f:
            for row in csv.DictReader(f):
                key = (int(row["env_steps"]), int(row["seed"]))
                found[key] = float(row["success_rate"])
    except (KeyError, TypeError, ValueError, csv.Error):
        return ["eval.csv has a row that is not (env_steps, seed, success_rate, ...) numbers"]
    bad = sorted(k for k in found if not _is_rate(found[k]))
    if bad:
        return [
            f"eval.csv success rate {found[bad[0]]!r} at step {bad[0][0]:,}, seed {bad[0][1]} is not in [0, 1]"
        ]
    differ = sorted(k for k in set(found) | set(expected) if not _close(found.get(k), expected.get(k)))
    if differ:
        step, seed = differ[0]
        return [
            f"eval.csv and metrics.jsonl disagree at step {step:,}, seed {seed} "
            f"({found.get(differ[0])} vs {expected.get(differ[0])}; {len(differ)} entries differ)"
        ]
    return []


def _close(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and abs(a - b) <= TOLERANCE


def _summary_problems(summary: Mapping[str, Any], evals: Sequence[Mapping[str, Any]]) -> list[str]:
    """A finished run's summary.json against its last evaluation."""
    if not evals:
        return ["summary.json says the run finished, but metrics.jsonl holds no evaluation"]
    last = evals[-1]
    problems = []
    steps = summary.get("env_steps_per_seed")
    if last.get("env_steps") != steps:
        problems.append(
            f"summary.json says {steps!r} env steps/seed, but the last evaluation in metrics.jsonl "
            f"is at {last.get('env_steps')!r}"
        )
    final = summary.get("final_success")
    if final is not None and (
        not isinstance(final, list)
        or not isinstance(last.get("success_rate"), list)
        or len(final) != len(last["success_rate"])
        or not all(
            _is_rate(v) and _close(float(v), float(w))
            for v, w in zip(final, last["success_rate"], strict=True)
        )
    ):
        problems.append(
            f"summary.json final_success {final!r} is not the last evaluation's {last.get('success_rate')!r}"
        )
    for key in ("wall_s", "compile_s"):
        v = summary.get(key)
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            problems.append(f"summary.json {key} is {v!r}, not a duration")
    return problems


def log_problems(run_dir: str, summary: Mapping[str, Any] | None, seeds: Sequence[int]) -> list[str]:
    """Every inconsistency of the run's logs (empty: its numbers can be reported). ``summary`` is
    the run's summary.json when it finished (None: checked as an unfinished run, whose last line
    may be torn by the kill that stopped it and is then dropped by the resume)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    records, problems = _jsonl_records(path)
    if summary is None and problems and problems[-1].startswith(f"metrics.jsonl line {_line_count(path)} "):
        problems.pop()  # the torn last line of a killed run: expected, repaired by its resume
    start = next((r for r in records if r.get("kind") == "event" and r.get("event") == "start"), None)
    seeds = list(start.get("seeds", seeds)) if start else list(seeds)
    evals = [r for r in records if r.get("kind") == "eval"]
    problems += _eval_problems(evals, len(seeds))
    if summary is not None:  # a kill may fall between an evaluation's two writes: only a finished run agrees
        problems += _csv_problems(os.path.join(run_dir, "eval.csv"), evals, seeds)
        problems += _summary_problems(summary, evals)
    return problems


def _line_count(path: str) -> int:
    with open(path, errors="replace") as f:
        return sum(1 for _ in f)
