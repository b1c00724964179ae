"""A pack of every method of Figure 1 that runs on device (and a learning-rate sweep) is one
vmapped learner; each of its runs logs what it logs alone, seed for seed, up to float32 rounding.

CPU, C MuJoCo backend, tiny sizes (FetchReach, 2 envs x 2 seeds, 32x32 nets, 400 env steps: two
evaluations, the second after a round of updates). One pack of ten runs -- the eight methods and two
more learning rates of ``her`` (the default is the third) -- against the ten single runs.

Not bit for bit: a single run is bit-identical to the program before packs were one learner, but
XLA rounds the batched matmuls of a wider member axis differently in the last bit (6e-8 in the
critic after 100 updates), and prioritised draws turn such differences into another sampled
transition now and then (a stratum boundary), so the runs drift apart: measured on the 2-core CPU
(2026-12-19), logged numbers within 1e-5 relative for the priority-free runs at the default
learning rate (6e-3 at 3e-3), up to 9e-2 for the prioritised ones, evaluation returns within 0.75 of a step per episode, success rates equal. The
bounds below hold those with a margin; the records, their steps and every count must be equal.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os

import pytest

from mjx_vcf.config.train import TrainConfig
from tests.runs import tiny_method_config

METHODS = ("uniform", "per", "her", "her+per", "semantic-per", "vlm-rb", "oracle-cf", "geometric-cf")
LEARNING_RATES = (1e-3, 3e-3)  # with the default 3e-4 of the 'her' run: a 3-value sweep
TIMING = {"chunk_seconds", "sps", "pack_sps", "wall_s", "compile_s", "startup_s"}


def configs(root: str) -> dict[str, TrainConfig]:
    out = {
        m: tiny_method_config(m, os.path.join(root, m), {"cf.forks_per_round": 2}, total_steps=400)
        for m in METHODS
    }
    for lr in LEARNING_RATES:
        name = f"her-lr{lr:g}"
        her = out["her"]
        out[name] = dataclasses.replace(
            her,
            out_dir=os.path.join(root, name),
            sac=dataclasses.replace(her.sac, actor_lr=lr, critic_lr=lr),
        )
    return out


def logged(run_dir: str) -> dict:
    """Every number a run logs that does not measure time: its train and eval records, eval.csv
    without its wall-clock column and summary.json's final success."""
    records = []
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            if r["kind"] in ("train", "eval"):
                records.append({k: v for k, v in r.items() if k not in TIMING})
    with open(os.path.join(run_dir, "eval.csv")) as f:
        rows = [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]
    with open(os.path.join(run_dir, "summary.json")) as f:
        summary = json.load(f)
    return {"records": records, "eval_csv": rows, "final_success": summary["final_success"]}


@pytest.fixture(scope="module")
def pack_and_singles(tmp_path_factory):
    from mjx_vcf.host.trainer import Trainer

    root = str(tmp_path_factory.mktemp("pack_equality"))
    packed = configs(os.path.join(root, "pack"))
    Trainer.packed(list(packed.values()), [c.out_dir for c in packed.values()]).run()
    single = configs(os.path.join(root, "single"))
    for c in single.values():
        Trainer(c, c.out_dir).run()
    return packed, single


def max_difference(got, want) -> float:
    """The largest relative difference of two logged trees of equal structure (raises when their
    structure, keys or any non-float value differ)."""
    if isinstance(got, dict):
        assert sorted(got) == sorted(want)
        return max([0.0, *(max_difference(got[k], want[k]) for k in got)])
    if isinstance(got, list):
        assert len(got) == len(want)
        return max([0.0, *(max_difference(a, b) for a, b in zip(got, want, strict=True))])
    if isinstance(got, float) and isinstance(want, float):
        return abs(got - want) / max(abs(want), 1.0)
    assert got == want
    return 0.0


LOSS_RTOL = {"uniform": 1e-4, "her": 1e-4}
"""Per run, how far its logged numbers may lie from its single run's (relative); others: 0.25."""
RETURN_ATOL = 2.0
"""How far an evaluation's mean return (in env steps of reward -1 per episode) may lie."""


def eval_rows(logs: dict) -> list[tuple]:
    return [
        (r["env_steps"], r["seed"], float(r["success_rate"]), float(r["mean_return"]))
        for r in logs["eval_csv"]
    ]


@pytest.mark.parametrize("name", [*METHODS, *(f"her-lr{lr:g}" for lr in LEARNING_RATES)])
def test_every_run_of_the_pack_logs_its_single_runs_numbers(pack_and_singles, name):
    packed, single = pack_and_singles
    got, want = logged(packed[name].out_dir), logged(single[name].out_dir)
    g_eval, w_eval = eval_rows(got), eval_rows(want)
    assert [r[:2] for r in g_eval] == [r[:2] for r in w_eval], name
    assert max(abs(g[2] - w[2]) for g, w in zip(g_eval, w_eval, strict=True)) <= 0.25, (
        name
    )  # one episode of 4
    assert max(abs(g[3] - w[3]) for g, w in zip(g_eval, w_eval, strict=True)) <= RETURN_ATOL, name
    diff = max_difference(got["records"], want["records"])
    print(f"{name}: largest relative difference from its single run {diff:.2e}")
    assert diff <= LOSS_RTOL.get(name, 0.25), name
    learned = [r for r in got["records"] if r.get("learning") and any(r["learning"])]
    assert learned, f"{name}: no update happened, the comparison saw no learning"


def test_the_sweep_learns_differently(pack_and_singles):
    """The three learning rates are three learners, not one copied three times."""
    packed, _ = pack_and_singles
    losses = {
        name: [r["critic_loss"] for r in logged(packed[name].out_dir)["records"] if "critic_loss" in r][-1]
        for name in ("her", *(f"her-lr{lr:g}" for lr in LEARNING_RATES))
    }
    assert len({tuple(v) for v in losses.values()}) == 3, losses
