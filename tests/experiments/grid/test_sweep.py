"""A grid spec's ``sweep``: each (method, env) cell once per combination of values, cells like any
other (own run directory, config hash, row in the report), packed into one vmapped learner by
``--pack`` where the swept fields are data (learning rates, gamma, PER exponents, ...)."""

from __future__ import annotations

import csv
import json
import os

import pytest

from mjx_vcf.cli import main
from mjx_vcf.errors import ConfigError
from mjx_vcf.experiments.grid.cells import plan, select
from mjx_vcf.experiments.grid.spec import spec_from_dict
from mjx_vcf.program.packing import pack_key
from tests.runs import TINY_GRID, assert_rows_close, eval_rows, write_grid_spec

LRS = [0.0003, 0.001]
SWEEP = {"sac": {"actor_lr": LRS}}


def test_a_sweep_plans_one_cell_per_point():
    spec = spec_from_dict(
        {**TINY_GRID, "methods": ["her", "per"], "sweep": {**SWEEP, "sac.tau": [0.005, 0.01]}}
    )
    assert spec.sweep == (("sac.actor_lr", tuple(LRS)), ("sac.tau", (0.005, 0.01)))
    cells = plan(spec)
    assert len(cells) == 2 * 2 * 2  # methods x actor_lr x tau
    first = cells[0]
    assert first.label == "her [sac.actor_lr=0.0003 sac.tau=0.005]"
    assert first.dir == os.path.join("cells", "ToyReach", "her~sac.actor_lr=0.0003~sac.tau=0.005")
    assert first.to_json()["sweep"] == {"sac.actor_lr": 0.0003, "sac.tau": 0.005}
    assert (first.config.sac.actor_lr, first.config.sac.tau) == (0.0003, 0.005)
    assert len({c.config_hash for c in cells}) == len(cells) and len({c.dir for c in cells}) == len(cells)
    # Learning rates and tau are data of one vmapped learner: every cell of the env packs together.
    assert len({pack_key(c.config) for c in cells}) == 1
    # A shape-changing field splits the pack, one per width.
    widths = plan(
        spec_from_dict({**TINY_GRID, "methods": ["her"], "sweep": {"sac.hidden": [[32, 32], [64, 64]]}})
    )
    assert [c.label for c in widths] == ["her [sac.hidden=32x32]", "her [sac.hidden=64x64]"]
    assert len({pack_key(c.config) for c in widths}) == 2
    # --only id= names one cell of a sweep (its method and env are shared).
    assert select(cells, [f"id={first.id}"]) == [first]
    assert len(select(cells, ["method=her"])) == 4


@pytest.mark.parametrize(
    ("sweep", "message"),
    [
        ({"sac.actor_lr": []}, "sweep.sac.actor_lr: expected a non-empty list of values"),
        ({"sac.actor_lr": 0.001}, "sweep.sac.actor_lr: expected a non-empty list of values, got 0.001"),
        ({"sac.actor_lr": [0.001, 0.001]}, "sweep.sac.actor_lr: duplicate values"),
        ({"seeds": [[1], [2]]}, "sweep: 'seeds' is one of the grid's own keys"),
        ({"sac.no_such_field": [1, 2]}, "no_such_field"),
        ("lr", "sweep: expected a mapping"),
    ],
)
def test_bad_sweeps_are_refused_clearly(sweep, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("[", r"\[")):
        plan(spec_from_dict({**TINY_GRID, "sweep": sweep}))


def test_a_packed_sweep_trains_its_cells_as_one_learner_and_reports_them(tmp_path, capsys):
    spec = write_grid_spec(tmp_path / "sweep.yaml", methods=["her"], sweep=SWEEP)
    out = str(tmp_path / "out")
    assert main(["grid", spec, "--out", out, "--pack", "--quiet"]) == 0
    assert capsys.readouterr().out.count("packed with 1 more") == 2  # one line per cell of the pack
    dirs = {lr: os.path.join(out, "cells", "ToyReach", f"her~sac.actor_lr={lr:g}") for lr in LRS}
    for lr, run_dir in dirs.items():
        with open(os.path.join(run_dir, "config.json")) as f:
            assert json.load(f)["sac"]["actor_lr"] == lr
        assert [r[0] for r in eval_rows(run_dir)] == [0, 200, 400]
    with open(os.path.join(out, "cells.csv")) as f:
        rows = {r["label"]: r for r in csv.DictReader(f)}
    assert {rows[f"her [sac.actor_lr={lr:g}]"]["status"] for lr in LRS} == {"done"}
    # One cell of the sweep alone, named by id: the packed cell's numbers (up to the test
    # processes' -O1 rounding; bit for bit under XLA's default: tests/program/test_pack_equality.py).
    alone = str(tmp_path / "alone")
    assert (
        main(["grid", spec, "--out", alone, "--only", "id=ToyReach/her [sac.actor_lr=0.001]", "--no-report"])
        == 0
    )
    alone_dir = os.path.join(alone, "cells", "ToyReach", "her~sac.actor_lr=0.001")
    assert_rows_close(eval_rows(alone_dir), eval_rows(dirs[0.001]))
    assert not os.path.exists(os.path.join(alone, "cells", "ToyReach", "her~sac.actor_lr=0.0003"))
