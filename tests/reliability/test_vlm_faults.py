"""The real anthropic provider inside a short verified-CF training run, against a local server that
injects transport and answer faults (fault_server.py), with a sentinel API key.

Asserted: training runs to the end; every fault kind is counted in the logs (NaN, inf and
negative priorities are injected into the same run: replaced and counted); the cost guard never
spends past the run budget and agrees with the server's bill; every counterfactual episode in the
replay buffer is one the verifier accepted (re-checked from the stored trajectory with the env's
own reward); and the key appears in no log, config, checkpoint, cache or cassette.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from mjx_vcf.config.train import TrainConfig
from tests.host.test_vlm_channel import _as_overrides
from tests.reliability.conftest import rel_config
from tests.reliability.fault_server import (
    DEFAULT_SCHEDULE,
    counterfactuals_accepted,
    train_through_faulty_api,
)
from tests.reliability.harness import rows
from tests.runs import FETCH_ENV

SENTINEL = "sk-ant-api03-RELIABILITY-SENTINEL-7f3a9c0e5b1d4a2f8e6c"
BUDGET_USD = 0.25
TIMEOUT_S = 1.0  # client timeout per attempt; the server's slow answers take longer
PRIORITY_FAULTS = "nan_priority@650,inf_priority@750,neg_priority@850"
"""Semantic PER priorities corrupted in the same run (the guard: replaced, counted, no stop)."""


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    """One verified-CF run (FetchReach, 2 seeds, 1000 env steps) through the fault server."""
    root = tmp_path_factory.mktemp("vlm_faults")
    run_dir = root / "run"
    base = rel_config(run_dir, env=FETCH_ENV, total_steps=1000, replay_capacity=1500, checkpoint_every=500)
    overrides = {
        "vlm.provider": "anthropic",
        "vlm.min_success": 0.0,
        "vlm.budget_usd": BUDGET_USD,
        "vlm.concurrency": 4,
        "vlm.cache_dir": str(root / "cache"),
        "vlm.record_dir": str(root / "cassettes" / "run.jsonl"),
        "cf.candidates": 4,
        "cf.forks_per_round": 2,
    }
    config = TrainConfig.for_method("verified-cf", **{**_as_overrides(base), **overrides})
    run = train_through_faulty_api(
        config, str(run_dir), SENTINEL, timeout_s=TIMEOUT_S, seed=3, device_faults=PRIORITY_FAULTS
    )
    return {**run, "root": root, "run_dir": run_dir}


def _last_train(run_dir) -> dict:
    return rows(run_dir, "train")[-1]


def test_training_completes_and_every_fault_is_counted(faulty_run):
    summary, api = faulty_run["summary"], faulty_run["api"]
    assert summary["env_steps_per_seed"] == 1000
    served = api.served
    assert set(served) == set(DEFAULT_SCHEDULE), dict(served)  # at least one full cycle of it
    last = _last_train(faulty_run["run_dir"])
    failures = {k.rsplit("/", 1)[1]: v for k, v in last.items() if k.startswith("vlm_metrics_vlm/failures/")}
    # Transport faults become typed failures after the SDK's retries; bad answers are rejected by
    # the parser. Which requests hit which mode depends on thread timing, so check the families.
    assert failures.keys() & {"rate_limited", "overloaded", "timeout", "connection"}, failures
    assert failures.keys() & {"prose_around_json", "wrong_keys", "non_finite", "not_json"}, failures
    assert last["vlm_answers"] > 0 and last["vlm_submitted"] > 0
    assert last["vlm_metrics_vlm/calls"] > last["vlm_metrics_vlm/parsed"]
    print(f"[figures] server answered {sum(served.values())} requests: {dict(served)}")
    print(f"[figures] client failures by kind: {failures}")


def test_budget_cap_holds_and_matches_the_servers_bill(faulty_run):
    last = _last_train(faulty_run["run_dir"])
    spent = last["vlm_cost_spent_usd"]
    assert 0 < spent <= BUDGET_USD
    assert last["vlm_cost_reserved_usd"] >= 0
    # Every answer the server billed was booked by the client's guard (and nothing else was).
    assert spent == pytest.approx(faulty_run["api"].billed_usd, rel=1e-6, abs=1e-9)
    assert last["vlm_cost_refused_budget"] > 0, "the budget never ran out: raise the run or lower it"
    print(
        f"[figures] spent ${spent:.4f} of ${BUDGET_USD}, server billed ${faulty_run['api'].billed_usd:.4f}, "
        f"{last['vlm_cost_refused_budget']:.0f} calls refused by the budget"
    )


def test_buffer_holds_only_verifier_accepted_counterfactuals(faulty_run):
    records = rows(faulty_run["run_dir"], "train")
    accepted = sum(r.get("vlm_accepted", 0) for r in records)
    written = sum(r.get("vlm_written", 0) for r in records)
    verified = sum(r.get("vlm_verified", 0) for r in records)
    # How many answers reach a chunk depends on the worker threads' timing (on a loaded CPU one
    # run verified a single proposal, and it was accepted), so a rejection is not guaranteed here;
    # the verifier's rejections are tested on their own (tests/channels/test_verifier.py).
    assert written == accepted and verified >= accepted >= 0 and verified > 0, (verified, accepted)
    # Re-verify what is stored: the env's own sparse reward must fire in every CF episode.
    checked, bad = counterfactuals_accepted(faulty_run["replay"], faulty_run["env"])
    assert bad == [], f"unaccepted rollouts stored at (seed, slot) {bad}"
    assert checked <= accepted
    print(f"[figures] proposals verified {verified:.0f}, accepted {accepted:.0f}, written {written:.0f}; ")
    print(f"[figures] counterfactual episodes in the final buffer {checked}, all re-verified")


def test_bad_priorities_are_replaced_counted_and_training_continues(faulty_run):
    """NaN, inf and negative |TD| at three steps of the same (Semantic PER) run: every bad row is
    counted, the run completed, and the final sum trees are finite, non-negative and consistent."""
    from mjx_vcf.learner.replay import sum_tree

    rejected = np.sum([r["td_rejected"] for r in rows(faulty_run["run_dir"], "train")], axis=0)
    np.testing.assert_array_equal(rejected, [6, 6])  # 3 faults x 2 updates per vector step, per seed
    prio = faulty_run["replay"].priority
    for seed in range(2):
        tree = jax.tree.map(lambda x, i=seed: x[i], prio.tree)
        leaves = np.asarray(sum_tree.all_leaves(tree))
        sums = np.array([op == sum_tree.SUM for op in tree.ops])
        assert np.isfinite(leaves[:, sums]).all() and (leaves[:, sums] >= 0).all()
        assert not np.isnan(leaves).any() and (leaves[:, ~sums] > 0).all()  # min channels: +inf = empty
        assert float(jax.jit(sum_tree.consistency_error)(tree)) == 0.0
        assert np.isfinite(float(prio.max_priority[seed]))


def test_api_key_appears_nowhere(faulty_run):
    api, root = faulty_run["api"], faulty_run["root"]
    assert any(SENTINEL in c for c in api.credentials), "the sentinel key was never sent"
    files = [p for p in root.rglob("*") if p.is_file()]
    kinds = {p.suffix for p in files}
    assert {".json", ".jsonl", ".csv"} <= kinds, kinds
    assert any("cache" in p.parts for p in files) and any("cassettes" in p.parts for p in files)
    for p in files:
        data = p.read_bytes()
        assert SENTINEL.encode() not in data and b"RELIABILITY-SENTINEL" not in data, p
    for text in (faulty_run["output"], json.dumps(faulty_run["summary"])):
        assert SENTINEL not in text and "RELIABILITY-SENTINEL" not in text
