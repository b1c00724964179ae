"""VLM failures are counted as what they are: calls in flight when a run ends are waited for up to
a bound, then counted (timed out / abandoned), never "made no call"; a spent budget is its own
outcome in the probe row, Table 1 and the run summary. Real sockets: the fault server on 127.0.0.1.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from mjx_vcf.config.train import TrainConfig
from tests.host.test_vlm_channel import _as_overrides
from tests.reliability.fault_server import FaultyMessagesAPI
from tests.runs import fetch_tiny_config as tiny_config

KEY = "sk-ant-api03-OUTCOME-SENTINEL-0000000000000000000000"


def _vlm_config(run_dir: Path, url: str, timeout_s: float, **vlm: object) -> TrainConfig:
    """A one-seed vlm-cf run of 1400 env steps whose call gate opens at 1000 (20 episodes)."""
    base = tiny_config(str(run_dir), seeds=(1,), total_steps=1400, eval_every=700, eval_episodes=2)
    overrides = {
        "vlm.provider": "anthropic",
        "vlm.base_url": url,
        "vlm.min_success": 0.0,
        "vlm.max_retries": 0,
        "vlm.timeout_s": timeout_s,
        "cf.forks_per_round": 2,
        **{f"vlm.{k}": v for k, v in vlm.items()},
    }
    return TrainConfig.for_method("vlm-cf", **{**_as_overrides(base), **overrides})


def _vlm_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("vlm")]


def test_calls_in_flight_at_the_end_are_counted_abandoned(tmp_path, monkeypatch, capsys) -> None:
    """The server never answers within the run (60 s, under a 30 s timeout): after the bounded
    end-of-run wait the calls still in flight are counted as abandoned, their sockets are shut, and
    the worker threads are gone at once; summary.json says how many calls were sent."""
    from mjx_vcf.host import vlm_channel
    from mjx_vcf.host.trainer import Trainer

    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    monkeypatch.setattr(vlm_channel, "END_WAIT_S", 1.0)
    run_dir = tmp_path / "run"
    with FaultyMessagesAPI(("timeout",), slow_s=60.0) as api:
        t0 = time.monotonic()
        summary = Trainer(_vlm_config(run_dir, api.base_url, timeout_s=30.0)).run()
        run_s = time.monotonic() - t0
        deadline = time.monotonic() + 3.0
        while _vlm_threads() and time.monotonic() < deadline:
            time.sleep(0.05)
        left = _vlm_threads()
    vlm = json.loads((run_dir / "summary.json").read_text())["vlm"]
    assert api.served["timeout"] >= 1 and vlm == summary["vlm"]
    assert vlm["calls"] >= api.served["timeout"] and vlm["failures"].get("abandoned", 0) >= 1, vlm
    assert "made no call" not in (vlm["warning"] or ""), vlm
    assert "abandoned" in vlm["warning"]
    assert not left, left  # nothing holds up the process exit
    assert run_s < 120, run_s
    assert "[train] warning: VLM channel" in capsys.readouterr().err


def test_calls_that_time_out_at_the_end_are_counted_as_timeouts(tmp_path, monkeypatch) -> None:
    """A 1 s timeout against a server that answers after 60 s: the calls still running at the end
    finish within the wait (their deadline) and are counted as timeouts, none as abandoned."""
    from mjx_vcf.host.trainer import Trainer

    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    run_dir = tmp_path / "run"
    with FaultyMessagesAPI(("timeout",), slow_s=60.0) as api:
        summary = Trainer(_vlm_config(run_dir, api.base_url, timeout_s=1.0)).run()
    vlm = summary["vlm"]
    assert api.served["timeout"] >= 1
    assert vlm["failures"].get("timeout", 0) == vlm["calls"] >= api.served["timeout"], vlm
    assert "abandoned" not in vlm["failures"] and "made no call" not in vlm["warning"]


def test_a_spent_budget_is_its_own_outcome_in_the_run_summary(tmp_path, monkeypatch, capsys) -> None:
    """A budget smaller than one call: every call is refused before it is sent; the summary counts
    them under budget_refused and the warning says so, instead of a bare 0 of N."""
    from mjx_vcf.host.trainer import Trainer

    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    run_dir = tmp_path / "run"
    with FaultyMessagesAPI(("ok",)) as api:
        summary = Trainer(_vlm_config(run_dir, api.base_url, timeout_s=5.0, budget_usd=0.0001)).run()
    vlm = summary["vlm"]
    assert api.served["ok"] == 0 and vlm["calls"] >= 1
    assert vlm["budget_refused"] == vlm["calls"], vlm
    assert "cost guard refused" in vlm["warning"] and "budget" in capsys.readouterr().err


def test_a_spent_budget_is_its_own_outcome_in_the_probe_and_table1(tmp_path, monkeypatch, capsys) -> None:
    """``vlm probe`` with a budget smaller than one call: the row says the calls were refused for
    the budget (not an ordinary parse 0/2), and Table 1 has a budget-refused column saying 2/2."""
    from mjx_vcf.cli import main
    from mjx_vcf.experiments.report.table1 import table1_section

    monkeypatch.setenv("ANTHROPIC_API_KEY", KEY)
    out = tmp_path / "probe"
    with FaultyMessagesAPI(("ok",)) as api:
        argv = ["vlm", "probe", "--provider", "anthropic", "--base-url", api.base_url, "--episodes", "2"]
        rc = main([*argv, "--budget", "0.0001", "--env", "FetchReach", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert api.served["ok"] == 0
    row_line = next(line for line in cap.out.splitlines() if "parse 0/2" in line)
    assert "(2 refused: budget spent)" in row_line, cap.out
    (summary,) = out.rglob("summary.json")
    assert json.loads(summary.read_text())["row"]["budget_refused"] == 2
    section = table1_section([str(out)], None, None)
    (row,) = section["rows"]
    assert row["budget_refused"] == 2 and "budget-refused" in section["markdown"]
    assert "| 0/2 | 2/2 |" in section["markdown"], section["markdown"]


@pytest.fixture(autouse=True)
def _no_vlm_threads_left():
    """Each test leaves no VLM worker behind for the next one."""
    yield
    deadline = time.monotonic() + 5.0
    while _vlm_threads() and time.monotonic() < deadline:
        time.sleep(0.05)
