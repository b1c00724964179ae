"""Nothing leaks between the learners of a pack: a NaN injected into one member's loss stops the
whole pack (before anything of that chunk is logged or saved) with a message naming that run and
seed only; the other members' numbers stay finite."""

from __future__ import annotations

import pytest

from mjx_vcf.host import checkpoint
from tests.runs import tiny_config, tiny_method_config


def test_a_nan_in_one_learner_stops_the_pack_naming_it(tmp_path, monkeypatch):
    from mjx_vcf.host.trainer import Trainer
    from mjx_vcf.program.health import TrainingDiverged

    # Members: her seeds 1, 2 (rows 0, 1), then per seeds 1, 2 (rows 2, 3).
    monkeypatch.setenv("MJX_VCF_FAULT", "nan_loss@250:3")
    monkeypatch.chdir(tmp_path)
    her_dir, per_dir = str(tmp_path / "her"), str(tmp_path / "per")
    runs = [tiny_config(her_dir, total_steps=400), tiny_method_config("per", per_dir, total_steps=400)]
    with pytest.raises(TrainingDiverged) as e:
        Trainer.packed(runs, [her_dir, per_dir]).run()
    message = str(e.value)
    assert message.startswith("per: non-finite critic_loss at env step 250 (seed 2)"), message
    assert "her" not in message.split(";")[0]
    assert message.endswith("the last good checkpoint (env step 200) is kept")
    assert checkpoint.steps(her_dir) == [2] and checkpoint.steps(per_dir) == [2]


def test_a_member_fault_spec_parses_and_kill_faults_take_no_member():
    from mjx_vcf.config.train import ConfigError
    from mjx_vcf.program import faults

    assert faults.parse("nan_loss@250:3") == (faults.Fault("nan_loss", 250, 3),)
    assert faults.parse("nan_loss@250") == (faults.Fault("nan_loss", 250, None),)
    for bad in ("nan_loss@250:x", "kill_ckpt_write@2:1", "nan_loss@:1"):
        with pytest.raises(ConfigError, match="cannot read"):
            faults.parse(bad)
