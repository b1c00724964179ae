"""The report's statistics and paper comparison on hand-made cells: seed statistics and Welch
differences by hand and against scipy, the paper's statements and values, Figure 1's markers and
the counterfactual channel's section."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from mjx_vcf.experiments.report import cell_results as cell_results_mod
from mjx_vcf.experiments.report import channels as channels_mod
from mjx_vcf.experiments.report import paper as paper_mod
from mjx_vcf.experiments.report import stats as stats_mod

T_975 = {1: 12.706204736174707, 2: 4.302652729911275}
"""Student t 97.5% quantiles (tables), for the hand computations."""


def test_seed_stats_by_hand():
    s = stats_mod.seed_stats([0.2, 0.5, 0.8])
    se = 0.3 / math.sqrt(3)
    assert (s.n, s.dof) == (3, 2)
    assert s.mean == pytest.approx(0.5) and s.sd == pytest.approx(0.3) and s.se == pytest.approx(se)
    assert (s.ci_low, s.ci_high) == pytest.approx((0.5 - T_975[2] * se, 0.5 + T_975[2] * se))
    one = stats_mod.seed_stats([0.4])
    assert one.mean == 0.4 and math.isnan(one.se) and one.fmt() == "0.40 (n=1)" and one.fmt_ci() == "n/a"
    # Average of independent cell means: SE = sqrt(sum SE^2) / k, CI at sum(n - 1) d.f.
    avg = stats_mod.average_stats([s, stats_mod.seed_stats([0.1, 0.2, 0.3])])
    assert avg.mean == pytest.approx(0.35) and avg.dof == 4
    assert avg.se == pytest.approx(math.sqrt(se**2 + (0.1 / math.sqrt(3)) ** 2) / 2)


# -- the paper comparison ------------------------------------------------------------------------------


def _fake_cell(
    method: str, env: str, finals: list[float], steps: int, provider=None, curve=None
) -> cell_results_mod.CellResult:
    """A finished cell; ``curve`` adds evaluations {env_steps: per-seed success} before the final one."""
    cell = {
        "method": method,
        "env": env,
        "label": method,
        "horizon": steps,
        "stand_in": provider == "geometric",
        "provider": provider,
        "seeds": [1, 2, 3],
        "dir": "x",
        "config_hash": "h",
    }
    points = {0: [0, 0, 0], **(curve or {}), steps: finals}
    return cell_results_mod.CellResult(
        cell,
        "done",
        "",
        "x",
        np.array(sorted(points)),
        np.array([points[k] for k in sorted(points)], np.float64),
        [1, 2, 3],
        stats=stats_mod.seed_stats(finals),
    )


def test_paper_comparison_statements():
    ref = {"method": "her", "env": "FetchSlide", "horizon": 250_000, "success": 0.18, "wording": "w"}
    same = paper_mod.compare_reference(ref, [_fake_cell("her", "FetchSlide", [0.15, 0.2, 0.25], 250_000)])
    assert "inside our 95% CI" in same["statement"] and "horizon" not in same["statement"]
    far = paper_mod.compare_reference(ref, [_fake_cell("her", "FetchSlide", [0.6, 0.62, 0.64], 500_000)])
    assert "different horizon (ours 500k, paper 250k)" in far["statement"]
    assert "ours differ: higher by 0.44" in far["statement"]
    vref = {
        "method": "verified-cf",
        "env": "FetchSlide",
        "horizon": 500_000,
        "success": 0.617,
        "wording": "w",
    }
    stand_in = paper_mod.compare_reference(
        vref, [_fake_cell("verified-cf", "FetchSlide", [0.6, 0.6, 0.6], 500_000, provider="geometric")]
    )
    assert "provider=geometric" in stand_in["statement"] and "not a VLM" in stand_in["statement"]


def test_a_longer_run_is_read_at_the_papers_horizon():
    """HER@250k off a 500k curve: the 250k evaluation is compared, within the paper's horizon."""
    ref = {"method": "her", "env": "FetchSlide", "horizon": 250_000, "success": 0.18, "wording": "w"}
    her = _fake_cell("her", "FetchSlide", [0.6, 0.62, 0.64], 500_000, curve={250_000: [0.1, 0.2, 0.3]})
    out = paper_mod.compare_reference(ref, [her])
    assert out["read_at"] == 250_000 and out["ours"]["mean"] == pytest.approx(0.2)
    assert "read off our 500k curve at its 250k evaluation" in out["statement"]
    assert "different horizon" not in out["statement"] and "inside our 95% CI" in out["statement"]
    assert out["ours_horizons"] == [250_000]
    # Without an evaluation at 250k the comparison stays a cross-horizon one.
    her = _fake_cell("her", "FetchSlide", [0.6, 0.62, 0.64], 500_000, curve={240_000: [0.1, 0.2, 0.3]})
    assert "different horizon (ours 500k, paper 250k)" in paper_mod.compare_reference(ref, [her])["statement"]


def test_welch_difference_matches_scipy():
    from scipy import stats as sps

    a, b = [0.55, 0.7, 0.6], [0.1, 0.25, 0.15, 0.2]
    d = stats_mod.difference_stats(a, b)
    welch = sps.ttest_ind(a, b, equal_var=False)
    low, high = welch.confidence_interval(0.95)
    assert d.mean == pytest.approx(np.mean(a) - np.mean(b))
    assert (d.ci_low, d.ci_high) == (pytest.approx(low), pytest.approx(high))
    assert d.dof == pytest.approx(welch.df)
    assert stats_mod.difference_statement(d) == "higher by 0.44: the 95% CI [0.29, 0.59] excludes 0"
    same = stats_mod.difference_stats([0.2, 0.3, 0.4], [0.25, 0.3, 0.35])
    assert stats_mod.difference_statement(same).startswith("no detectable difference")
    flat = stats_mod.difference_stats([0.0, 0.0, 0.0], [0.05, 0.05, 0.05])
    assert flat.se == 0 and math.isnan(flat.ci_low) and "no CI" in stats_mod.difference_statement(flat)
    # The envs average: mean of the differences, SE = sqrt(sum SE^2) / k, Satterthwaite d.f.
    e = stats_mod.difference_stats([0.3, 0.4, 0.2], [0.1, 0.1, 0.15])
    avg = stats_mod.average_differences([d, e])
    var = d.se**2 + e.se**2
    assert avg.mean == pytest.approx((d.mean + e.mean) / 2) and avg.se == pytest.approx(math.sqrt(var) / 2)
    assert avg.dof == pytest.approx(var**2 / (d.se**4 / d.dof + e.se**4 / e.dof))
    t = sps.t.ppf(0.975, avg.dof)
    assert avg.ci_low == pytest.approx(avg.mean - t * avg.se)


def test_differences_from_her_and_the_papers_differences():
    from mjx_vcf.experiments.report import differences as diff_mod

    grid = {"envs": ["FetchPush", "FetchPickAndPlace"], "methods": ["her", "geometric-cf", "per"]}
    results = [
        _fake_cell("her", "FetchPush", [0.1, 0.2, 0.15], 500_000),
        _fake_cell("geometric-cf", "FetchPush", [0.5, 0.6, 0.55], 500_000),
        _fake_cell("per", "FetchPush", [0.0, 0.05, 0.0], 200_000),  # shorter, no 200k point in HER's curve
        _fake_cell("her", "FetchPickAndPlace", [0.3, 0.4, 0.35], 500_000, curve={250_000: [0.1, 0.1, 0.2]}),
        _fake_cell(
            "geometric-cf", "FetchPickAndPlace", [0.3, 0.5, 0.4], 500_000, curve={250_000: [0.1, 0.2, 0.2]}
        ),
        _fake_cell("per", "FetchPickAndPlace", [0.0, 0.0, 0.1], 250_000),  # read at HER's 250k point
    ]
    rows = {(r["env"], r["label"]): r for r in diff_mod.difference_rows(grid, results)}
    push = rows[("FetchPush", "geometric-cf")]
    assert push["horizon"] == 500_000 and push["stats"]["mean"] == pytest.approx(0.4)
    assert "higher by 0.40" in push["statement"]
    assert (
        rows[("FetchPush", "per")]["stats"] is None
        and "different horizons" in rows[("FetchPush", "per")]["statement"]
    )
    pnp = rows[("FetchPickAndPlace", "per")]
    assert pnp["horizon"] == 250_000 and pnp["stats"]["mean"] == pytest.approx(0.1 / 3 - 0.4 / 3)
    averages = {a["label"]: a for a in diff_mod.average_rows(grid, list(rows.values()))}
    assert averages["geometric-cf"]["stats"]["mean"] == pytest.approx((0.4 + 0.05) / 2)
    assert averages["per"]["stats"] is None and "incomplete: FetchPush" in averages["per"]["statement"]
    # The paper's "+0.05 over HER on FetchPickAndPlace at 250k", from both curves' 250k points.
    ref = {
        "method": "geometric-cf",
        "baseline": "her",
        "env": "FetchPickAndPlace",
        "horizon": 250_000,
        "difference": 0.05,
        "wording": "w",
    }
    out = paper_mod.compare_difference(ref, results)
    assert out["ours"]["mean"] == pytest.approx(0.5 / 3 - 0.4 / 3)
    assert "the paper's +0.05 lies inside our 95% CI" in out["statement"]
    missing = paper_mod.compare_difference({**ref, "method": "verified-cf", "horizon": 500_000}, results)
    assert missing["ours"] is None and "verified-cf not in this grid" in missing["statement"]


def test_figure1_marks_the_papers_values(tmp_path, monkeypatch):
    from mjx_vcf.experiments.report import figures as figures_mod

    drawn = []
    monkeypatch.setattr(figures_mod, "save_figure", lambda fig, stem: drawn.append(fig) or [stem])
    grid = {"name": "g", "envs": ["FetchSlide"], "methods": ["her", "per"], "seeds": [1, 2, 3]}
    results = [_fake_cell(m, "FetchSlide", [0.1, 0.2, 0.3], 500_000) for m in ("her", "per")]
    reference = {
        "results": [
            {"method": "her", "env": "FetchSlide", "horizon": 250_000, "success": 0.18},
            {"method": "per", "envs": ["FetchSlide", "FetchPush"], "horizon": 1, "success": 0.5},
        ]
    }
    figures_mod.plot_figure1(grid, results, str(tmp_path / "fig1"), reference)
    (ax,) = drawn[0].axes
    marks = [c for c in ax.collections if c.get_label() == "paper (its horizon)"]
    assert len(marks) == 1 and np.allclose(marks[0].get_offsets()[0][1], 0.18)  # the average is no bar's
    assert "250k" in [t.get_text() for t in ax.texts]


def test_counterfactual_channel_curves_and_section(tmp_path):
    """The report's channel view from a CF cell's logged metrics: acceptance = accepted / proposed
    per chunk (undefined, not 0, while nothing is proposed), the whole-run rate weights chunks by
    their proposals, and non-CF cells are left out."""
    cf_dir, her_dir = tmp_path / "cf", tmp_path / "her"
    for d in (cf_dir, her_dir):
        d.mkdir()
    rows = [
        {"kind": "event", "env_steps": 0, "event": "start", "seeds": [1, 2]},
        {"kind": "train", "env_steps": 100, "cf_proposals": [0.0, 0.0], "cf_accepted": [0.0, 0.0],
         "cf_written": [0.0, 0.0], "cf_buffer_share": [0.0, 0.0]},
        {"kind": "train", "env_steps": 200, "cf_proposals": [4.0, 2.0], "cf_accepted": [3.0, 2.0],
         "cf_written": [3.0, 2.0], "cf_buffer_share": [0.1, 0.05]},
        {"kind": "train", "env_steps": 300, "cf_proposals": [4.0, 4.0], "cf_accepted": [1.0, 4.0],
         "cf_written": [1.0, 4.0], "cf_buffer_share": [0.12, 0.15]},
    ]  # fmt: skip
    (cf_dir / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    (her_dir / "metrics.jsonl").write_text(
        json.dumps({"kind": "train", "env_steps": 100, "critic_loss": [0.1, 0.2]}) + "\n"
    )

    def result(label, run_dir):
        cell = {"env": "FetchPush", "label": label, "seeds": [1, 2]}
        return cell_results_mod.CellResult(
            cell, "done", "", str(run_dir), np.zeros(0), np.zeros((0, 2)), [1, 2]
        )

    curves = channels_mod.channel_curves([result("oracle-cf", cf_dir), result("her", her_dir)])
    assert [c.label for c in curves] == ["oracle-cf"]
    c = curves[0]
    assert c.steps.tolist() == [100, 200, 300]
    acc = c.acceptance
    assert np.all(np.isnan(acc[0])) and acc[1].tolist() == [0.75, 1.0] and acc[2].tolist() == [0.25, 1.0]
    assert math.isclose(c.overall_acceptance(), (3 + 2 + 1 + 4) / (4 + 2 + 4 + 4))
    text = "\n".join(channels_mod.channels_section(curves))
    assert "| FetchPush | oracle-cf | 2.33 | 0.714 | 0.120 / 0.150 |" in text
    paths = channels_mod.plot_channels(
        {"envs": ["FetchPush"], "name": "t", "seeds": [1, 2]}, curves, str(tmp_path / "ch")
    )
    assert all(os.path.getsize(p) > 0 for p in paths)
