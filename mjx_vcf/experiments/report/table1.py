"""Table 1 (the VLM probe): ``python -m mjx_vcf.experiments.probe.vlm_probe`` output directories pooled into one row
per (variant, provider, model, judge), with Fisher's exact test of teleport collapse between two
rows, and the section of RESULTS.md that shows them.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

from mjx_vcf.errors import UserError
from mjx_vcf.experiments.report.stats import fisher_contrast, seed_stats
from mjx_vcf.experiments.report.tables import md_table
from mjx_vcf.vlm.core.types import TELEPORT_RADIUS_M, budget_refused

PROBE_VARIANT_ORDER = ("NARRATIVE", "ACTION", "ACHIEVED_GOAL", "ALL")
"""Table 1's row order."""


@dataclasses.dataclass(frozen=True)
class ProbeRun:
    """One ``python -m mjx_vcf.experiments.probe.vlm_probe`` output directory (summary.json row + results.jsonl)."""

    path: str
    row: dict[str, Any]
    episodes: list[dict[str, Any]]


def find_probe_runs(dirs: Sequence[str]) -> tuple[list[ProbeRun], list[str]]:
    """Probe runs under ``dirs`` (recursively), and notes on any skipped directory."""
    runs, notes = [], []
    for root in dirs:
        if not os.path.isdir(root):
            continue
        for dirpath, _dirnames, filenames in sorted(os.walk(root)):
            if "summary.json" not in filenames:
                continue
            try:
                with open(os.path.join(dirpath, "summary.json")) as f:
                    data = json.load(f)
            except (OSError, ValueError) as e:
                notes.append(f"{dirpath}: summary.json is unreadable ({e}; skipped)")
                continue
            row = data.get("row") if isinstance(data, dict) else None
            if not isinstance(row, dict) or "variant" not in row:
                continue  # some other summary.json (e.g. a training run's)
            if "results.jsonl" not in filenames:
                notes.append(
                    f"{dirpath}: no results.jsonl beside summary.json (skipped: episodes cannot be pooled)"
                )
                continue
            with open(os.path.join(dirpath, "results.jsonl")) as f:
                episodes = [json.loads(line) for line in f if line.strip()]
            runs.append(ProbeRun(dirpath, row, episodes))
    return runs, notes


def _judged(ep: Mapping[str, Any], key: str) -> float | None:
    j = ep.get("judgement")
    if not j or not j.get("ok") or not j.get("judgement"):
        return None
    return float(j["judgement"][key])


def table1_rows(runs: Sequence[ProbeRun]) -> list[dict[str, Any]]:
    """One row per (variant, provider, model, judge), episodes pooled over envs and runs."""
    groups: dict[tuple[str, str, str, str], list[ProbeRun]] = {}
    for run in runs:
        r = run.row
        key = (r["variant"], r["provider"], str(r["model"]), str(r.get("judge") or ""))
        groups.setdefault(key, []).append(run)
    rows = []
    for (variant, provider, model, judge), members in groups.items():
        eps = [ep for run in members for ep in run.episodes]
        props = [ep["proposal"] for ep in eps]
        dists = [
            p["proposal"]["teleport_distance"]
            for p in props
            if p.get("ok") and p.get("proposal") and p["proposal"].get("teleport_distance") is not None
        ]
        collapsed = sum(d < TELEPORT_RADIUS_M for d in dists)
        plaus = [v for v in (_judged(ep, "plausibility") for ep in eps) if v is not None]
        prog = [v for v in (_judged(ep, "goal_progress") for ep in eps) if v is not None]
        ver = [ep["verified_success"] for ep in eps if ep.get("verified_success") is not None]
        rows.append(
            {
                "id": f"{variant}/{provider}:{model}",
                "variant": variant,
                "provider": provider,
                "model": model,
                "judge": judge or None,
                "envs": sorted({run.row["env"] for run in members}),
                "runs": [run.path for run in members],
                "n": len(eps),
                "parsed": sum(bool(p.get("ok")) for p in props),
                "budget_refused": sum(
                    budget_refused((ep.get("localisation"), ep.get("proposal"), ep.get("judgement")))
                    for ep in eps
                ),
                "plausibility": seed_stats(plaus).to_json(),
                "goal_progress": seed_stats(prog).to_json(),
                "teleport_collapsed": collapsed,
                "teleport_n": len(dists),
                "verified_success": sum(bool(v) for v in ver),
                "verified_n": len(ver),
            }
        )
    order = {v: i for i, v in enumerate(PROBE_VARIANT_ORDER)}
    rows.sort(
        key=lambda r: (order.get(r["variant"], len(order)), r["provider"], r["model"], r["judge"] or "")
    )
    return rows


def _fmt_ms(d: Mapping[str, Any]) -> str:
    if not d["n"]:
        return "n/a (no judge)"
    return f"{d['mean']:.2f} ± {d['se']:.2f}" if d.get("se") is not None else f"{d['mean']:.2f} (n={d['n']})"


def fmt_teleport(k: int, n: int) -> str:
    return f"{k}/{n} ({100 * k / n:.0f}%)" if n else "n/a"


def table1_contrast(rows: Sequence[Mapping[str, Any]], ids: Sequence[str]) -> dict[str, Any]:
    """Fisher's test of teleport collapse between the two Table-1 rows named by ``ids``."""
    by_id = {r["id"]: r for r in rows}
    missing = [i for i in ids if i not in by_id]
    if missing:
        raise UserError(
            f"teleport contrast: no Table-1 row {', '.join(missing)}; rows: {', '.join(by_id) or '(none)'}"
        )
    ra, rb = by_id[ids[0]], by_id[ids[1]]
    if not ra["teleport_n"] or not rb["teleport_n"]:
        return {"rows": list(ids), "error": "a row has no corrective positions (teleport n/a): no test"}
    return {
        "rows": list(ids),
        **fisher_contrast(
            (ra["teleport_collapsed"], ra["teleport_n"]), (rb["teleport_collapsed"], rb["teleport_n"])
        ),
    }


def table1_section(
    probe_dirs: Sequence[str], contrast: Sequence[str] | None, reference: Mapping[str, Any] | None
) -> dict[str, Any]:
    """Table 1's rows, notes, contrast and the paper's own contrast recomputed, with their markdown."""
    runs, notes = find_probe_runs(probe_dirs)
    rows = table1_rows(runs)
    out: dict[str, Any] = {"probe_dirs": list(probe_dirs), "rows": rows, "notes": notes, "contrast": None}
    lines = []
    if not rows:
        looked = ", ".join(f"`{d}`" for d in probe_dirs) or "(no directories given)"
        lines.append(
            f"No probe data: no `python -m mjx_vcf.experiments.probe.vlm_probe` output under {looked}. Run the probe "
            "(`--out` one of those directories, or pass `mjx-vcf report DIR --probes PROBE_DIR`) to fill "
            "this table."
        )
    else:
        lines.append(
            md_table(
                [
                    "variant",
                    "model (provider)",
                    "judge",
                    "envs",
                    "n",
                    "parsed",
                    "budget-refused",
                    "plausibility",
                    "goal-progress",
                    "teleport-collapse",
                    "fork-verified",
                ],
                [
                    [
                        r["variant"],
                        f"{r['model']} ({r['provider']})",
                        r["judge"] or "none",
                        ", ".join(r["envs"]),
                        r["n"],
                        f"{r['parsed']}/{r['n']}",
                        f"{r['budget_refused']}/{r['n']}",
                        _fmt_ms(r["plausibility"]),
                        _fmt_ms(r["goal_progress"]),
                        fmt_teleport(r["teleport_collapsed"], r["teleport_n"]),
                        fmt_teleport(r["verified_success"], r["verified_n"]),
                    ]
                    for r in rows
                ],
            )
        )
        lines.append(
            "\nBudget-refused: episodes with a call our cost guard refused (run budget spent or the "
            "per-call cap), never sent, so they say nothing about the model. "
            "Teleport-collapse: corrective positions within 5 cm of the desired goal, among parsed proposals "
            "that carry a position. Row ids for a contrast: " + ", ".join(f"`{r['id']}`" for r in rows) + "."
        )
        if contrast:
            try:
                c = table1_contrast(rows, contrast)
            except UserError as e:
                c = {"rows": list(contrast), "error": str(e)}
            out["contrast"] = c
            if "error" in c:
                lines.append(f"\nTeleport contrast {contrast[0]} vs {contrast[1]}: {c['error']}.")
            else:
                lines.append(
                    f"\nFisher's exact test (two-sided), teleport-collapse `{contrast[0]}` "
                    f"{fmt_teleport(*c['a'])} vs `{contrast[1]}` {fmt_teleport(*c['b'])}: "
                    f"odds ratio {c['odds_ratio']:.3g}, p = {c['p_value']:.3g}."
                )
        else:
            lines.append(
                "\nNo teleport contrast chosen (set `table1.contrast` in the grid YAML or `--contrast A B`)."
            )
    lines += [f"\n- skipped: {n}" for n in notes]
    ref = (reference or {}).get("table1_contrast")
    if ref:
        check = fisher_contrast(tuple(ref["a"]["counts"]), tuple(ref["b"]["counts"]))
        out["paper_contrast_check"] = {**ref, **check}
        lines.append(
            f"\nThe paper's own contrast, recomputed from its counts: {ref['a']['label']} "
            f"{fmt_teleport(*ref['a']['counts'])} vs {ref['b']['label']} {fmt_teleport(*ref['b']['counts'])}, "
            f"Fisher's exact two-sided p = {check['p_value']:.4f} (paper: “{ref['wording']}”)."
        )
    out["markdown"] = "\n".join(lines)
    return out
