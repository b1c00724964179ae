"""A pack of every method of Figure 1 that runs on device (and a learning-rate sweep) is one
vmapped learner; each of its runs logs what it logs alone, seed for seed, bit for bit.

CPU, C MuJoCo backend, tiny sizes (FetchReach, 2 envs x 2 seeds, 32x32 nets, 400 env steps: two
evaluations, the second after a round of updates). One pack of ten runs -- the eight methods and two
more learning rates of ``her`` (the default is the third) -- against the ten single runs.

Bit for bit: the members of a pack are one vmapped learner whose member axis is as wide as the
pack, and on XLA:CPU every reduction is XLA's own loop once its YNNPACK library fusions are off
(``envs/xla_cpu.py``; with them on, the same member's sums took another kernel at 4 or 16 members
and its critic drifted from the single run by 6e-8 after 100 updates, which prioritised draws turned
into other samples: ``benchmarks/reduction_width_bench.py``). So every logged number that does not
measure time, eval.csv and the summary's final success are equal, not close (with XLA's default
LLVM optimisation: see :func:`pack_and_singles`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys

import pytest

from mjx_vcf.config.train import TrainConfig
from tests.runs import FETCH_ENV, tiny_method_config

METHODS = ("uniform", "per", "her", "her+per", "semantic-per", "vlm-rb", "oracle-cf", "geometric-cf")
LEARNING_RATES = (1e-3, 3e-3)  # with the default 3e-4 of the 'her' run: a 3-value sweep
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TIMING = {"time", "chunk_seconds", "sps", "pack_sps", "wall_s", "compile_s", "startup_s"}


def configs(root: str) -> dict[str, TrainConfig]:
    out = {
        m: tiny_method_config(
            m, os.path.join(root, m), {"cf.forks_per_round": 2}, env=FETCH_ENV, total_steps=400
        )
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


def train_all(root: str) -> None:
    """The pack of every run, then each run alone, under ``root`` (``pack/``, ``single/``)."""
    from mjx_vcf.host.trainer import Trainer

    packed = configs(os.path.join(root, "pack"))
    Trainer.packed(list(packed.values()), [c.out_dir for c in packed.values()]).run()
    for c in configs(os.path.join(root, "single")).values():
        Trainer(c, c.out_dir).run()


LLVM_O1 = "--xla_backend_optimization_level=1"
"""The test processes' compile setting (tests/conftest.py), which a user's run does not have."""


@pytest.fixture(scope="module")
def pack_and_singles(tmp_path_factory):
    """The runs train in a subprocess with XLA's default LLVM optimisation, as a user's run does:
    under the test processes' -O1 the non-prioritised members of this 20-learner pack logged
    losses that differ from their single runs' in the last bit (1.5e-7 relative at most on the
    2-core CPU, 2026-12-24; evaluations and the prioritised members were equal), so the equality
    holds for the setting users train with, not for every LLVM setting."""
    root = str(tmp_path_factory.mktemp("pack_equality"))
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").replace(LLVM_O1, "").strip()}
    code = f"import envs; from tests.program.test_pack_equality import train_all; train_all({root!r})"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True)
    return configs(os.path.join(root, "pack")), configs(os.path.join(root, "single"))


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


@pytest.mark.parametrize("name", [*METHODS, *(f"her-lr{lr:g}" for lr in LEARNING_RATES)])
def test_every_run_of_the_pack_logs_its_single_runs_numbers(pack_and_singles, name):
    packed, single = pack_and_singles
    got, want = logged(packed[name].out_dir), logged(single[name].out_dir)
    diff = max_difference(got["records"], want["records"])
    print(f"{name}: largest relative difference from its single run {diff:.2e}")
    assert got == want, name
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


@pytest.mark.parametrize("name", ["oracle-cf", "geometric-cf"])
def test_the_counterfactual_runs_proposed_and_verified(pack_and_singles, name):
    """Their equality covers the shared verifier rollout only if candidates went through it."""
    packed, _ = pack_and_singles
    records = [r for r in logged(packed[name].out_dir)["records"] if "cf_proposals" in r]
    assert sum(sum(r["cf_proposals"]) for r in records) > 0, f"{name} proposed nothing"
