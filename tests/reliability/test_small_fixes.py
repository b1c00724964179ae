"""Smaller input and housekeeping fixes: strict grid seeds, safe grid names,
valid fields listed, a missing --reference refused, the total_steps round-up said, and MuJoCo's
warning log written into the run folder."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mjx_vcf.errors import PREFIX
from tests.reliability.test_run_dir import TINY_TRAIN
from tests.runs import tiny_config
from tests.runs import write_grid_spec as _write_spec


def _one_line(capsys) -> str:
    cap = capsys.readouterr()
    lines = cap.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), cap.err
    return lines[0]


@pytest.mark.parametrize("seeds", [[1.7, 2.2], [True, False], [1, "two"]], ids=["floats", "bools", "word"])
def test_grid_refuses_seeds_that_are_not_integers(seeds, tmp_path, capsys) -> None:
    from mjx_vcf.cli import main

    spec = _write_spec(tmp_path / "g.yaml", seeds=seeds)
    assert main(["grid", spec, "--out", str(tmp_path / "out")]) == 2
    assert "seeds: expected a list of integers" in _one_line(capsys)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["../escape", "a/b", "..", "..\\x"])
def test_grid_refuses_a_name_that_is_a_path(name, tmp_path, capsys, monkeypatch) -> None:
    from mjx_vcf.cli import main

    monkeypatch.chdir(tmp_path)  # the default output is results/<name>, relative to here
    spec = _write_spec(tmp_path / "g.yaml", name=name)
    assert main(["grid", spec]) == 2
    assert "must be one plain directory name" in _one_line(capsys)
    assert sorted(os.listdir(tmp_path)) == ["g.yaml"]


def test_unknown_field_lists_the_valid_ones(tmp_path, capsys) -> None:
    from mjx_vcf.cli import main

    assert main([*TINY_TRAIN, "--out", str(tmp_path / "r"), "--set", "sac.gama=0.9"]) == 2
    line = _one_line(capsys)
    assert "unknown field sac.gama (valid sac fields: " in line and "gamma" in line and "actor_lr" in line
    assert main([*TINY_TRAIN, "--out", str(tmp_path / "r"), "--set", "totl_steps=9"]) == 2
    line = _one_line(capsys)
    assert "unknown config field 'totl_steps' (valid: " in line and "total_steps" in line


def test_report_refuses_a_missing_reference(tmp_path, capsys) -> None:
    from mjx_vcf.cli import main

    missing = str(tmp_path / "missing.yaml")
    assert main(["report", str(tmp_path), "--reference", missing]) == 2
    assert f"--reference {missing}: no such file" in _one_line(capsys)


def test_total_steps_round_up_is_one_line(tmp_path, capsys) -> None:
    from mjx_vcf.host.trainer import Trainer

    Trainer(tiny_config(str(tmp_path / "a"), seeds=(1,), total_steps=250))  # rounds of 100
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "[train] total_steps 250 is not a whole number of rounds of 100 env steps/seed "
        "(num_envs x episode horizon): training runs 300 env steps/seed"
    ]
    Trainer(tiny_config(str(tmp_path / "b"), seeds=(1,), total_steps=300))
    assert capsys.readouterr().err == ""  # a whole number of rounds: silent


def test_mujoco_warnings_go_to_the_run_folder(tmp_path, capsys, monkeypatch) -> None:
    import mujoco

    from mjx_vcf.host.trainer import mujoco_warnings_to

    cwd, run_dir = tmp_path / "cwd", tmp_path / "run"
    cwd.mkdir(), run_dir.mkdir()
    monkeypatch.chdir(cwd)
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><freejoint/><geom size=".1"/></body></worldbody></mujoco>'
    )
    restore = mujoco_warnings_to(str(run_dir))
    try:
        for _ in range(3):  # unstable physics (MuJoCo warns once per kind and MjData)
            data = mujoco.MjData(model)
            data.qvel[:] = np.nan
            mujoco.mj_step(model, data)
    finally:
        restore()
    assert mujoco.get_mju_user_warning() is None
    assert os.listdir(cwd) == []  # no MUJOCO_LOG.TXT in the working directory
    log = (run_dir / "MUJOCO_LOG.TXT").read_text()
    assert log.count("WARNING: Nan, Inf or huge value in QVEL") == 3
    cap = capsys.readouterr()
    assert cap.out == "" and len(cap.err.splitlines()) == 1 and "[train] mujoco warning: Nan" in cap.err
