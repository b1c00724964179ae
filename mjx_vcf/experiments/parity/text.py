"""The parity suite's report as text: plain tables or markdown, one block per task and section
(:mod:`mjx_vcf.experiments.parity.suite` computes the numbers).
"""

from __future__ import annotations

from typing import Any


def _fmt(x: float) -> str:
    if x == 0:
        return "0"
    return f"{x:.2e}" if abs(x) < 1e-3 or abs(x) >= 1e4 else f"{x:.4f}"


def _mm(x: float) -> str:
    return f"{x * 1000:.3f}" if x >= 1e-6 or x == 0 else f"{x * 1000:.1e}"


def format_report(r: dict[str, Any], markdown: bool = False) -> str:
    """Human-readable report (plain text or markdown tables)."""
    lines: list[str] = []
    h = (lambda s: f"### {s}") if markdown else (lambda s: f"== {s} ==")

    def table(header: list[str], rows: list[list[str]]) -> None:
        if markdown:
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            lines.extend("| " + " | ".join(row) + " |" for row in rows)
        else:
            widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
            for row in [header, *rows]:
                lines.append("  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)))
        lines.append("")

    lines.append(("## " if markdown else "#### ") + f"{r['task']}  ({r['seconds']:.0f} s)")
    lines.append("")
    if "constants" in r:
        c = r["constants"]
        lines.append(h("constants"))
        lines.append(f"TaskSpec fields that differ from gymnasium: {c['mismatched_fields'] or 'none'}")
        lines.append(
            "env-setup snapshot vs gymnasium, max |diff|: original "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in c["snapshot_original_max_abs_diff"].items())
            + "; trimmed "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in c["snapshot_trimmed_max_abs_diff"].items())
        )
        lines.append("")
    if "obs" in r:
        o = r["obs"]
        lines.append(h("observation"))
        lines.append(
            f"{o['states']} states: max |ours - gym| "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in o["max_abs_error"].items())
            + f" (worst entry {o['worst_observation_entry']}); reward mismatches {o['reward_mismatches']}, "
            f"is_success mismatches {o['success_mismatches']}"
        )
        lines.append("")
    if "reset" in r:
        s = r["reset"]
        lines.append(h("reset distribution"))
        table(["coordinate", "KS p"], [[k, _fmt(v)] for k, v in s["ks_p"].items()])
        lines.append(
            f"power check, our {s['power_probe']} shifted: "
            + ", ".join(f"by {k} -> KS p = {_fmt(p)}" for k, p in s["shifted_ks_p"].items())
        )
        if "goal_table_z_max_abs_diff" in s:
            lines.append(
                f"goal z on the table: max |z - height_offset| {_fmt(s['goal_table_z_max_abs_diff'])}"
            )
        if "in_the_air" in s:
            a = s["in_the_air"]
            lines.append(
                f"in-the-air goals: gym {a['gym']:.3f} [{a['gym_ci'][0]:.3f}, {a['gym_ci'][1]:.3f}], "
                f"ours {a['ours']:.3f} [{a['ours_ci'][0]:.3f}, {a['ours_ci'][1]:.3f}], Fisher p = {_fmt(a['fisher_p'])}"
            )
        lines.append(
            f"reset state for gymnasium's object xy: max |diff| {_fmt(s['reset_state_max_abs_diff'])} "
            f"(object xy float32 rounding {_fmt(s['reset_object_xy_float32_rounding'])})"
        )
        lines.append("")
    if "dynamics" in r:
        lines.append(h("dynamics vs gymnasium (per-step position error, mm)"))
        rows = []
        for label, d in r["dynamics"].items():
            for kind in ("random", "scripted"):
                e = d[kind]
                row = [label, kind, str(e["episodes"])]
                for part in ("grip", "object"):
                    if part in e:
                        row += [_mm(e[part]["median"]), _mm(e[part]["max"]), _mm(e[part]["final_mean"])]
                    else:
                        row += ["-", "-", "-"]
                row.append(_fmt(e["state_max_abs_diff"]))
                rows.append(row)
        table(
            [
                "backend",
                "actions",
                "eps",
                "grip median",
                "grip max",
                "grip final mean",
                "object median",
                "object max",
                "object final mean",
                "max abs qpos,qvel diff",
            ],
            rows,
        )
    if "contacts" in r:
        lines.append(h("contact census (gymnasium original model, fraction of steps)"))
        for kind, c in r["contacts"].items():
            lines.append(
                f"{kind}: {c['steps']} steps, {c['contact_steps']} pair-steps, dropped by trimming: "
                f"{c['dropped_frac_of_contact_steps']:.3f}"
            )
            table(
                ["pair", "steps frac", "in trimmed"],
                [[" / ".join(p["pair"]), f"{p['steps_frac']:.3f}", p["fate"]] for p in c["pairs"][:12]],
            )
    if "scripted" in r:
        lines.append(h("scripted controller success (final step)"))
        rows = []
        for label, s in r["scripted"].items():
            pr = s["paired"]
            rows.append(
                [
                    label,
                    f"{s['gym']:.3f} [{s['gym_ci'][0]:.3f}, {s['gym_ci'][1]:.3f}] n={s['gym_n']}",
                    f"{s['ours']:.3f} [{s['ours_ci'][0]:.3f}, {s['ours_ci'][1]:.3f}] n={s['ours_n']}",
                    _fmt(s["fisher_p"]),
                    "yes" if s["equal_within_cis"] else "NO",
                    f"{pr['ours_success']:.3f} (both {pr['both']}, only gym {pr['only_gym']}, "
                    f"only ours {pr['only_ours']}; McNemar p {_fmt(pr['mcnemar_p'])})",
                ]
            )
        table(["backend", "gym", "ours", "Fisher p", "equal", "paired (gym's initial states)"], rows)
    return "\n".join(lines)
