"""Table 1 built from probe outputs, with Fisher's exact test."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mjx_vcf.experiments.report import table1 as table1_mod

# -- Table 1 --------------------------------------------------------------------------------------------


def _probe_run(root, name: str, variant: str, provider: str, model: str, dists, scores) -> None:
    d = root / name
    d.mkdir(parents=True)
    row = {
        "env": "FetchPush",
        "variant": variant,
        "provider": provider,
        "model": model,
        "judge": "anthropic:claude-opus-4-7",
        "n": len(dists),
    }
    (d / "summary.json").write_text(json.dumps({"row": row, "metrics": {}}))
    with open(d / "results.jsonl", "w") as f:
        for i, (dist, (plaus, prog)) in enumerate(zip(dists, scores, strict=True)):
            ep = {
                "episode": i,
                "proposal": {"ok": True, "proposal": {"teleport_distance": dist}},
                "judgement": {"ok": True, "judgement": {"plausibility": plaus, "goal_progress": prog}},
                "verified_success": None,
            }
            f.write(json.dumps(ep) + "\n")


def test_table1_from_probe_outputs_with_fisher(tmp_path):
    from mjx_vcf.experiments.probe import vlm_probe

    _probe_run(
        tmp_path,
        "opus",
        "ACHIEVED_GOAL",
        "anthropic",
        "opus",
        [0.01, 0.02, 0.0, 0.03],
        [(0.2, 1.0), (0.4, 0.9), (0.6, 1.0), (0.6, 1.0)],
    )
    _probe_run(
        tmp_path,
        "gpt",
        "ACHIEVED_GOAL",
        "openai-compatible",
        "gpt-4o",
        [0.2, 0.1, 0.3, 0.08, 0.12, 0.2],
        [(0.8, 0.8)] * 6,
    )
    # One real probe output (geometric rules, no judge), so the reader follows the probe's format.
    assert (
        vlm_probe.main(
            [
                "--env",
                "FetchPush",
                "--variant",
                "ALL",
                "--provider",
                "geometric",
                "--episodes",
                "1",
                "--out",
                str(tmp_path / "real"),
                "--no-verify",
            ]
        )
        == 0
    )
    runs, notes = table1_mod.find_probe_runs([str(tmp_path)])
    rows = {r["id"]: r for r in table1_mod.table1_rows(runs)}
    assert not notes and set(rows) == {
        "ACHIEVED_GOAL/anthropic:opus",
        "ACHIEVED_GOAL/openai-compatible:gpt-4o",
        "ALL/geometric:rules-v1",
    }
    opus = rows["ACHIEVED_GOAL/anthropic:opus"]
    assert (opus["n"], opus["teleport_collapsed"], opus["teleport_n"]) == (4, 4, 4)
    assert opus["plausibility"]["mean"] == pytest.approx(0.45)
    assert opus["plausibility"]["se"] == pytest.approx(np.std([0.2, 0.4, 0.6, 0.6], ddof=1) / 2)
    assert rows["ALL/geometric:rules-v1"]["plausibility"]["n"] == 0
    c = table1_mod.table1_contrast(
        list(rows.values()), ["ACHIEVED_GOAL/openai-compatible:gpt-4o", "ACHIEVED_GOAL/anthropic:opus"]
    )
    assert (c["a"], c["b"]) == ([0, 6], [4, 4]) and c["p_value"] == pytest.approx(1 / 210)
    section = table1_mod.table1_section(
        [str(tmp_path)], ["ACHIEVED_GOAL/openai-compatible:gpt-4o", "ACHIEVED_GOAL/anthropic:opus"], None
    )
    assert "4/4 (100%)" in section["markdown"] and "p = 0.00476" in section["markdown"]
    assert "0.45 ± 0.10" in section["markdown"]
    empty = table1_mod.table1_section([str(tmp_path / "none")], None, None)
    assert empty["markdown"].startswith("No probe data") and empty["rows"] == []
