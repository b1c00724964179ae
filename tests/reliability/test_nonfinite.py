"""NaN / inf injected into observations, rewards, losses and priorities inside the jitted program.

Faults come from ``MJX_VCF_FAULT`` (mjx_vcf.program.faults), a static flag of the compiled program.
Observations, rewards and losses stop the run at the env step where the value appeared, naming
the source, before anything is saved, so the last good checkpoint is what a resume would use.
Priorities have a documented guard instead: an unusable |TD| gets the insertion priority and is
counted (``td_rejected``), and training goes on.

End-to-end runs elsewhere, to share their compilations: a NaN observation through the CLI (exit
status 3, one line, then resumed) in test_kill_resume.py; NaN, inf and negative priorities inside
the VLM fault run in test_vlm_faults.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_vcf.config.sampler import SamplerConfig
from mjx_vcf.config.train import ConfigError
from mjx_vcf.host import checkpoint
from mjx_vcf.learner.replay import buffer, per, sampling, sum_tree
from mjx_vcf.program import faults
from tests.reliability.conftest import rel_config

# -- the fault mechanism ------------------------------------------------------------------------------


def test_fault_specs_parse_and_unknown_ones_fail_clearly():
    plan = faults.FaultPlan.from_env(2, {"MJX_VCF_FAULT": "nan_obs@300, neg_priority@450,kill_ckpt_write@4"})
    assert plan.faults == (faults.Fault("nan_obs", 300), faults.Fault("neg_priority", 450))
    assert plan.faults[1].source == "priority" and plan.faults[1].value == -1.0
    for bad in ("nan_obs", "nan_obs@x", "nan_weights@3", "neg_obs@3", "kill_now@1"):
        with pytest.raises(ConfigError, match="MJX_VCF_FAULT: cannot read"):
            faults.parse(bad)


def test_no_fault_compiles_the_same_program():
    """Unset, ``inject`` returns its argument itself at trace time: nothing is traced."""
    x = jnp.arange(4.0)
    assert faults.FaultPlan().inject("reward", x, jnp.int32(5)) is x
    plan = faults.FaultPlan((faults.Fault("nan_reward", 6),), stride=2)

    def f(p, x, step):
        return p.inject("reward", x, step) * 2

    clean = str(jax.make_jaxpr(lambda x, s: f(faults.FaultPlan(), x, s))(x, jnp.int32(0)))
    assert clean == str(jax.make_jaxpr(lambda x, s: x * 2)(x, jnp.int32(0)))
    hit = jax.jit(lambda x, s: f(plan, x, s))
    assert np.isnan(np.asarray(hit(x, jnp.int32(6)))[0]) and np.isnan(np.asarray(hit(x, jnp.int32(7)))[0])
    assert np.isfinite(np.asarray(hit(x, jnp.int32(8)))).all()  # only the vector step reaching 6
    assert np.isfinite(np.asarray(hit(x, jnp.int32(5)))).all()


def test_health_report_names_the_earliest_and_most_upstream_source():
    from mjx_vcf.program.health import TrainingDiverged, check_health

    none = np.full((2, 2), -1)
    health = {k: none for k in ("observation", "reward", "critic_loss", "actor_loss", "alpha_loss")}
    check_health({**health, "td_rejected": none}, (1, 2), "kept")  # all clean: no error
    bad = {
        **health,
        "critic_loss": np.array([[-1, -1], [350, -1]]),
        "reward": np.array([[-1, -1], [350, 350]]),
    }
    with pytest.raises(TrainingDiverged) as e:
        check_health(bad, (1, 2), "the last good checkpoint (env step 200) is kept")
    assert str(e.value).startswith(
        "non-finite reward at env step 350 (seeds 1, 2); also non-finite: critic_loss (step 350)"
    )
    assert str(e.value).endswith("the last good checkpoint (env step 200) is kept")


# -- stopping runs ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("fault", "source"), [("nan_reward@250", "reward"), ("inf_loss@250", "critic_loss")])
def test_nonfinite_reward_or_loss_stops_at_its_step(fault, source, tmp_path, monkeypatch):
    from mjx_vcf.host.trainer import Trainer
    from mjx_vcf.program.health import TrainingDiverged

    monkeypatch.setenv("MJX_VCF_FAULT", fault)
    monkeypatch.chdir(tmp_path)  # NaN physics makes MuJoCo write MUJOCO_LOG.TXT into the cwd
    run_dir = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=rf"^non-finite {source} at env step 250 \(seeds 1, 2\)") as e:
        Trainer(rel_config(run_dir, total_steps=400), str(run_dir)).run()
    assert str(e.value).endswith("the last good checkpoint (env step 200) is kept")
    assert checkpoint.steps(str(run_dir)) == [2]


# -- the priority guard itself ---------------------------------------------------------------------------


def test_update_gives_unusable_td_the_insertion_priority():
    config = SamplerConfig("per")
    e, horizon = 4, 10
    ep, t = jnp.array([0, 1, 2, 3, 0, 1]), jnp.array([5, 5, 5, 5, 6, 6])
    td = jnp.array([jnp.nan, jnp.inf, -2.0, -jnp.inf, 3e38, 0.5])

    @jax.jit  # one compilation: eager tree loops cost seconds on CPU
    def scenario(td):
        state = buffer.init(e * horizon, horizon, 3, 2, 1)
        state = state.replace(priority=sampling.init_priority(config, e, horizon))
        batch = buffer.EpisodeBatch(
            obs=jnp.zeros((e, horizon + 1, 3)),
            achieved_goal=jnp.zeros((e, horizon + 1, 2)),
            desired_goal=jnp.zeros((e, 2)),
            action=jnp.zeros((e, horizon, 1)),
        )
        state, slots, _ = buffer.add(state, batch)
        state = sampling.on_insert(state, slots, config)
        state = sampling.update(state, jnp.array([0, 1]), jnp.array([0, 0]), jnp.array([8.0, 3.0]), config)
        new = sampling.update(state, ep, t, td, config)
        return state.priority.max_priority, new.priority, sampling.rejected_td(td, config)

    max_p, prio, rejected = scenario(td)
    assert int(rejected) == 4 and int(sampling.rejected_td(td, SamplerConfig("uniform"))) == 0
    leaves = np.asarray(sum_tree.all_leaves(prio.tree))
    assert np.isfinite(leaves).all() and (leaves > 0).all()
    np.testing.assert_allclose(leaves[[5, 15, 25, 35], 0], float(max_p))  # the four unusable rows
    np.testing.assert_allclose(leaves[6, 0], float(per.base_priority(jnp.float32(3e38), config)), rtol=1e-6)
    assert float(prio.max_priority) >= float(max_p) and np.isfinite(float(prio.max_priority))
    assert float(jax.jit(sum_tree.consistency_error)(prio.tree)) == 0.0
