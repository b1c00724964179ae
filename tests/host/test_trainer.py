"""Trainer pieces on CPU at tiny size: buffer, HER, normaliser, SAC loss pieces, a short training
run, checkpoint round trip and exact resume."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_vcf.config.her import HERConfig
from mjx_vcf.config.train import ConfigError, SACConfig, TrainConfig
from mjx_vcf.learner import normalizer, sac
from mjx_vcf.learner.networks import sample_action
from mjx_vcf.learner.replay import buffer, her

T = 50


def _episodes(rng: np.random.Generator, b: int, obs_size: int = 25) -> buffer.EpisodeBatch:
    return buffer.EpisodeBatch(
        obs=jnp.asarray(rng.normal(size=(b, T + 1, obs_size)), jnp.float32),
        achieved_goal=jnp.asarray(rng.normal(size=(b, T + 1, 3)), jnp.float32),
        desired_goal=jnp.asarray(rng.normal(size=(b, 3)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, size=(b, T, 4)), jnp.float32),
    )


# -- replay buffer ---------------------------------------------------------------------------------


def test_buffer_ring_mask_and_ids():
    rng = np.random.default_rng(0)
    state = buffer.init(5 * T, T, 25, 3, 4)  # 5 episodes
    b1 = _episodes(rng, 3)
    state, slots, ids = buffer.add(state, b1)
    np.testing.assert_array_equal(slots, [0, 1, 2])
    np.testing.assert_array_equal(ids, [0, 1, 2])
    b2 = _episodes(rng, 4)
    mask = jnp.array([True, False, True, True])
    state, slots, ids = buffer.add(state, b2, mask, source=buffer.SOURCE_COUNTERFACTUAL)
    # Masked-in rows are packed: slots 3, 4 then the ring wraps to 0.
    np.testing.assert_array_equal(slots, [3, -1, 4, 0])
    np.testing.assert_array_equal(ids, [3, -1, 4, 5])
    assert int(state.num_episodes) == 5 and int(state.insert_pos) == 1
    np.testing.assert_array_equal(state.obs[0], b2.obs[3])  # overwritten by the wrap
    np.testing.assert_array_equal(state.obs[1], b1.obs[1])
    np.testing.assert_array_equal(state.source, [1, 0, 0, 1, 1])
    np.testing.assert_array_equal(state.episode_id, [5, 1, 2, 3, 4])


def test_localisation_results_respect_episode_ids():
    rng = np.random.default_rng(1)
    state = buffer.init(3 * T, T, 25, 3, 4)
    state, slots, ids = buffer.add(state, _episodes(rng, 3))
    # A result for slot 0's old episode arrives after slot 0 was overwritten: stale.
    state, _, _ = buffer.add(state, _episodes(rng, 1))
    state, applied, stale = buffer.set_localisation(
        state,
        slots=jnp.array([0, 1, 2]),
        episode_ids=jnp.array([0, 1, 2]),
        t_fail=jnp.array([10, 20, 99]),
        score=jnp.array([0.5, 0.7, 0.9]),
        valid=jnp.array([True, True, False]),
    )
    np.testing.assert_array_equal(applied, [False, True, False])
    np.testing.assert_array_equal(stale, [True, False, False])
    np.testing.assert_array_equal(state.t_fail, [-1, 20, -1])
    np.testing.assert_allclose(state.score, [0.0, 0.7, 0.0])


# -- HER ---------------------------------------------------------------------------------------------


def test_her_future_goals_come_from_the_same_episode_future():
    rng = np.random.default_rng(2)
    state = buffer.init(8 * T, T, 25, 3, 4)
    state, _, _ = buffer.add(state, _episodes(rng, 8))
    ep, t = buffer.sample_uniform(state, jax.random.key(0), 4096)

    def reward(ag, g):
        return -(jnp.linalg.norm(ag - g, axis=-1) > 0.05).astype(jnp.float32)

    batch = her.make_batch(jax.random.key(1), state, ep, t, reward, HERConfig("future", 4))
    ep, t = np.asarray(ep), np.asarray(t)
    relabelled = np.asarray(batch.relabelled)
    goal_step = np.asarray(batch.goal_step)
    ag = np.asarray(state.achieved_goal)
    assert abs(relabelled.mean() - 0.8) < 0.03
    r = relabelled
    assert np.all(goal_step[r] > t[r]) and np.all(goal_step[r] <= T)
    np.testing.assert_array_equal(np.asarray(batch.goal)[r], ag[ep[r], goal_step[r]])
    np.testing.assert_array_equal(np.asarray(batch.goal)[~r], np.asarray(state.desired_goal)[ep[~r]])
    # Rewards are the env's function of (next achieved goal, goal); relabelling with the very next
    # achieved goal must give reward 0.
    expected = -(np.linalg.norm(ag[ep, t + 1] - np.asarray(batch.goal), axis=-1) > 0.05).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(batch.reward), expected.astype(np.float32))
    nxt = r & (goal_step == t + 1)
    assert nxt.sum() > 0 and np.all(np.asarray(batch.reward)[nxt] == 0.0)
    # Future offsets cover the whole remaining episode (not just the next step).
    assert (goal_step[r] - t[r]).max() > 25
    np.testing.assert_array_equal(np.asarray(batch.next_obs), np.asarray(state.obs)[ep, t + 1])


def test_her_final_and_none():
    rng = np.random.default_rng(3)
    state = buffer.init(4 * T, T, 25, 3, 4)
    state, _, _ = buffer.add(state, _episodes(rng, 4))
    ep, t = buffer.sample_uniform(state, jax.random.key(0), 512)
    zero = lambda ag, g: jnp.zeros(ag.shape[:-1])  # noqa: E731
    final = her.make_batch(jax.random.key(1), state, ep, t, zero, HERConfig("final", 4))
    r = np.asarray(final.relabelled)
    np.testing.assert_array_equal(
        np.asarray(final.goal)[r], np.asarray(state.achieved_goal)[np.asarray(ep)[r], T]
    )
    none = her.make_batch(jax.random.key(1), state, ep, t, zero, HERConfig("none", 4))
    assert not np.asarray(none.relabelled).any()
    with pytest.raises(ValueError, match="unknown HER strategy"):
        HERConfig("past")


# -- normaliser and SAC pieces --------------------------------------------------------------------------


def test_running_stats_match_numpy():
    rng = np.random.default_rng(4)
    stats = normalizer.init(3)
    chunks = [rng.normal(loc=[1, -2, 5], scale=[0.1, 3, 10], size=(n, 3)) for n in (1, 7, 100, 1000)]
    for c in chunks:
        stats = normalizer.update(stats, jnp.asarray(c))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.std, allx.std(0), rtol=1e-4)
    z = normalizer.normalize(stats, jnp.asarray(allx[:5]), clip=5.0)
    np.testing.assert_allclose(
        z, np.clip((allx[:5] - allx.mean(0)) / allx.std(0), -5, 5), rtol=1e-3, atol=1e-3
    )


def test_tanh_gaussian_log_prob_matches_formula():
    mean = jnp.array([[0.3, -1.2], [2.0, 0.0]])
    log_std = jnp.array([[-0.5, 0.1], [0.0, -2.0]])
    action, logp = sample_action(mean, log_std, jax.random.key(0))
    pre = np.arctanh(np.clip(np.asarray(action, np.float64), -1 + 1e-7, 1 - 1e-7))
    std = np.exp(np.asarray(log_std, np.float64))
    gauss = -0.5 * ((pre - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = (gauss - np.log(1 - np.tanh(pre) ** 2)).sum(-1)
    np.testing.assert_allclose(logp, expected, rtol=1e-3, atol=1e-3)


def test_sac_losses_match_hand_computation():
    cfg = SACConfig(hidden=(8, 8), init_alpha=0.5, gamma=0.9)
    nets = sac.make_nets(cfg, 2)
    state = sac.init(nets, jax.random.key(0), 3, 2, cfg)
    rng = np.random.default_rng(5)
    b = 16
    batch = sac.Batch(
        x=jnp.asarray(rng.normal(size=(b, 3)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (b, 2)), jnp.float32),
        reward=jnp.asarray(-rng.integers(0, 2, b), jnp.float32),
        next_x=jnp.asarray(rng.normal(size=(b, 3)), jnp.float32),
        weight=jnp.asarray(rng.uniform(0.2, 1.0, b), jnp.float32),
    )
    key = jax.random.key(9)
    loss, _ = sac.critic_loss(state.critic_params, nets, state, batch, key, cfg)
    # By hand: sample a' from the actor at x', target = r + gamma (min Q'(x', a') - alpha log pi(a'|x')).
    mean, log_std = nets.actor.apply(state.actor_params, batch.next_x)
    a2, logp2 = sample_action(mean, log_std, key)
    q_next = np.asarray(nets.critic.apply(state.target_critic_params, batch.next_x, a2))
    target = np.asarray(batch.reward) + 0.9 * (q_next.min(0) - 0.5 * np.asarray(logp2))
    q = np.asarray(nets.critic.apply(state.critic_params, batch.x, batch.action))
    w = np.asarray(batch.weight)
    expected = sum(0.5 * np.mean(w * (q[i] - target) ** 2) for i in range(2))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    # Alpha loss: -E[log_alpha * (logp + target_entropy)] with target entropy -action_size.
    logp = jnp.array([0.5, -1.0, 2.0])
    np.testing.assert_allclose(
        float(sac.alpha_loss(jnp.log(0.5), logp, -2.0)),
        -np.log(0.5) * np.mean(np.asarray(logp) - 2.0),
        rtol=1e-6,
    )
    # One update changes all parameters, keeps everything finite, moves the target by tau.
    new, metrics, td = sac.update(nets, state, batch, key, cfg)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert td.shape == (b,)
    leaf_old = jax.tree.leaves(state.target_critic_params)[0]
    leaf_new_critic = jax.tree.leaves(new.critic_params)[0]
    leaf_new_target = jax.tree.leaves(new.target_critic_params)[0]
    np.testing.assert_allclose(
        leaf_new_target, 0.995 * leaf_old + 0.005 * leaf_new_critic, rtol=1e-5, atol=1e-7
    )


# -- config --------------------------------------------------------------------------------------------


def test_config_errors_are_clear():
    with pytest.raises(ConfigError, match="unknown method 'nope'; valid: uniform, her"):
        TrainConfig.for_method("nope")
    bad = [
        ({"env": "FetchDance"}, "env 'FetchDance' unknown"),
        ({"num_envs": -1}, "num_envs must be > 0"),
        ({"sac.batch_size": 10**7}, "exceeds replay_capacity"),
        ({"sac.gamma": 1.5}, "sac.gamma must be in"),
        ({"utd": 0.3, "num_envs": 1}, "whole number"),
        ({"backend": "mjx", "collision": "original"}, "runs only on the mujoco backend"),
    ]
    for overrides, message in bad:
        with pytest.raises(ConfigError, match=message):
            TrainConfig.for_method("her", **overrides).validate()
    with pytest.raises(ConfigError, match="unknown field sac.gama"):
        TrainConfig.for_method("her", **{"sac.gama": 0.9})
    with pytest.raises(ConfigError, match="expected an integer"):
        TrainConfig.for_method("her", total_steps="lots")
    cfg = TrainConfig.for_method("her", seeds="1,2", **{"sac.hidden": "64,64"})
    assert cfg.seeds == (1, 2) and cfg.sac.hidden == (64, 64)
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_cli_user_errors_are_one_line(capsys):
    from mjx_vcf.cli import main

    assert main(["train", "--method", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mjx-vcf: error: unknown method")
    assert main(["train", "--env", "FetchPush", "--num-envs", "0"]) == 2
    assert "num_envs must be > 0" in capsys.readouterr().err
    assert main(["eval", "/nonexistent/run"]) == 2
    assert "not a run directory" in capsys.readouterr().err


# -- a tiny training run ------------------------------------------------------------------------------


def tiny_config(out_dir: str, **overrides) -> TrainConfig:
    base = TrainConfig.for_method(
        "her",
        env="FetchReach",
        backend="mujoco",
        total_steps=600,
        num_envs=2,
        warmup_steps=100,
        eval_every=200,
        eval_episodes=4,
        checkpoint_every=200,
        replay_capacity=2000,
        seeds=(1, 2),
        out_dir=out_dir,
        tensorboard=False,
        progress=False,
        **{"sac.hidden": (32, 32), "sac.batch_size": 32},
    )
    return dataclasses.replace(base, **overrides)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    from mjx_vcf.host.trainer import Trainer

    run_dir = str(tmp_path_factory.mktemp("tiny_run"))
    summary = Trainer(tiny_config(run_dir), run_dir).run()
    return run_dir, summary


def _eval_rows(run_dir: str) -> list[tuple]:
    rows = []
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            if r["kind"] == "eval":
                rows.append((r["env_steps"], tuple(r["success_rate"]), tuple(r["mean_return"])))
    return rows


def _train_rows(run_dir: str) -> list[tuple]:
    rows = []
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            if r["kind"] == "train":
                rows.append((r["env_steps"], tuple(r["critic_loss"]), tuple(r["q_mean"])))
    return rows


def test_tiny_training_runs_with_finite_losses(tiny_run):
    run_dir, summary = tiny_run
    assert summary["env_steps_per_seed"] == 600
    rows = _train_rows(run_dir)
    assert [r[0] for r in rows] == [200, 400, 600]
    losses = np.array([r[1] for r in rows])
    assert np.all(np.isfinite(losses)) and np.all(losses[1:] > 0)
    for name in ("config.json", "eval.csv", "learning_curve.png", "summary.json"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    assert [r[0] for r in _eval_rows(run_dir)] == [0, 200, 400, 600]
    # Start-up (process start to the first training chunk) is logged once per attempt, after the
    # compile it includes, and summarised.
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        events = [r for r in map(json.loads, f) if r["kind"] == "event"]
    names = [e["event"] for e in events]
    assert names.count("training") == 1 and names.index("compiled") < names.index("training")
    startup = events[names.index("training")]["startup_s"]
    assert startup >= events[names.index("compiled")]["compile_s"] > 0
    assert summary["startup_s"] == startup


def test_checkpoint_resume_reproduces_the_uninterrupted_run(tiny_run, tmp_path):
    from mjx_vcf.host.trainer import Trainer

    full_dir, _ = tiny_run
    part_dir = str(tmp_path / "part")
    # Same run, stopped after its checkpoint at 400 steps...
    Trainer(tiny_config(part_dir, total_steps=400), part_dir).run()
    with open(os.path.join(part_dir, "config.json")) as f:
        saved = json.load(f)
    saved["total_steps"] = 600
    with open(os.path.join(part_dir, "config.json"), "w") as f:
        json.dump(saved, f)
    # ...then resumed to 600: every logged number equals the uninterrupted run's.
    Trainer(TrainConfig.from_dict(saved), part_dir).run(resume=True)
    assert _eval_rows(part_dir) == _eval_rows(full_dir)
    assert _train_rows(part_dir) == _train_rows(full_dir)


def test_resume_with_another_thread_count_reproduces_the_uninterrupted_run(tiny_run, tmp_path, monkeypatch):
    """The first half on one thread, the resumed half with the env batch split three ways: every
    logged number equals the uninterrupted run's (which ran on the default thread count)."""
    from envs.physics import MujocoPhysics
    from mjx_vcf.host.trainer import Trainer

    monkeypatch.setattr(MujocoPhysics, "min_chunk", 1)  # split even these 4- and 8-env batches
    full_dir, _ = tiny_run
    part_dir = str(tmp_path / "part")
    Trainer(tiny_config(part_dir, total_steps=400, threads=1), part_dir).run()
    Trainer(tiny_config(part_dir, threads=3), part_dir).run(resume=True)
    with open(os.path.join(part_dir, "metrics.jsonl")) as f:
        assert sum('"event": "resume"' in line for line in f) == 1
    assert _eval_rows(part_dir) == _eval_rows(full_dir)
    assert _train_rows(part_dir) == _train_rows(full_dir)


# -- packed programs: several methods stepping one env batch ----------------------------------------


def tiny_method_config(method: str, out_dir: str, dotted: dict | None = None, **overrides) -> TrainConfig:
    """``tiny_config``'s run settings under another method preset (``dotted``: e.g. cf.* fields)."""
    base = tiny_config(out_dir)
    shared = {f: getattr(base, f) for f in ("env", "backend", "total_steps", "num_envs", "warmup_steps",
                                           "eval_every", "eval_episodes", "checkpoint_every", "replay_capacity",
                                           "seeds", "out_dir", "tensorboard", "progress")}  # fmt: skip
    dotted = {"sac.hidden": (32, 32), "sac.batch_size": 32, **(dotted or {})}
    config = TrainConfig.for_method(method, **shared, **dotted)
    return dataclasses.replace(config, **overrides)


def _cf_rows(run_dir: str) -> list[tuple]:
    from mjx_vcf.host.runlog import metrics_rows

    return [
        (r["env_steps"], tuple(r["cf_proposals"]), tuple(r["cf_accepted"]))
        for r in metrics_rows(run_dir)
        if r["kind"] == "train"
    ]


@pytest.fixture(scope="session")
def packed_runs(tiny_run, tmp_path_factory):
    """her (the tiny run's config), oracle-cf and geometric-cf (snapshots in two groups only;
    closed- and open-loop candidates verified in one shared rollout), each alone and all three
    packed. (A PER run with another seed count is packed in the checkpoint test below.)"""
    from mjx_vcf.host.trainer import Trainer

    root = tmp_path_factory.mktemp("packed")
    configs = {
        "her": tiny_config(str(root / "her")),
        "oracle-cf": tiny_method_config("oracle-cf", str(root / "oracle-cf"), {"cf.forks_per_round": 2}),
        "geometric-cf": tiny_method_config(
            "geometric-cf", str(root / "geometric-cf"), {"cf.forks_per_round": 2}
        ),
    }
    single = {"her": tiny_run[0]}
    for m in ("oracle-cf", "geometric-cf"):
        single[m] = str(root / f"single_{m}")
        Trainer(configs[m], single[m]).run()
    dirs = [c.out_dir for c in configs.values()]
    summaries = Trainer.packed(list(configs.values()), dirs).run()
    return configs, single, dict(zip(configs, dirs, strict=True)), summaries


def test_packed_runs_equal_their_single_runs(packed_runs):
    configs, single, packed, summaries = packed_runs
    assert [s["method"] for s in summaries] == list(configs)
    for m in configs:
        assert _eval_rows(packed[m]) == _eval_rows(single[m]), m
        assert _train_rows(packed[m]) == _train_rows(single[m]), m
        with open(os.path.join(packed[m], "summary.json")) as f:
            assert json.load(f)["packed_with"] == list(configs)
    for m in ("oracle-cf", "geometric-cf"):
        rows = _cf_rows(packed[m])
        assert rows == _cf_rows(single[m]), m
        assert sum(sum(r[1]) for r in rows) > 0, f"{m} proposed nothing: the shared rollout went untested"


def test_packed_checkpoints_are_single_run_checkpoints(tiny_run, tmp_path):
    """A pack stopped at 400 steps: one of its runs resumes alone, then the pack resumes from the
    newest round both runs have (the lone run is already further) -- and every number equals the
    uninterrupted single runs'."""
    from mjx_vcf.host.trainer import Trainer

    her_dir, per_dir = str(tmp_path / "her"), str(tmp_path / "per")
    her400, per400 = (
        tiny_config(her_dir, total_steps=400),
        tiny_method_config("per", per_dir, total_steps=400, seeds=(3,)),  # another seed count
    )
    Trainer.packed([her400, per400], [her_dir, per_dir]).run()
    Trainer(dataclasses.replace(her400, total_steps=600), her_dir).run(resume=True)
    assert _eval_rows(her_dir) == _eval_rows(tiny_run[0])
    her600, per600 = (
        dataclasses.replace(her400, total_steps=600),
        dataclasses.replace(per400, total_steps=600),
    )
    Trainer.packed([her600, per600], [her_dir, per_dir]).run(resume=True)
    per_alone = str(tmp_path / "per_alone")
    Trainer(dataclasses.replace(per600, out_dir=per_alone), per_alone).run()
    assert _eval_rows(per_dir) == _eval_rows(per_alone) and len(_eval_rows(per_dir)[0][1]) == 1
    assert _train_rows(per_dir) == _train_rows(per_alone)
    assert _eval_rows(her_dir) == _eval_rows(tiny_run[0])
    assert _train_rows(her_dir) == _train_rows(tiny_run[0])


def test_unpackable_runs_are_refused_clearly(tmp_path):
    from mjx_vcf.host.trainer import Trainer
    from mjx_vcf.program.program import Program

    a = tiny_config(str(tmp_path / "a"))
    with pytest.raises(ConfigError, match="differ in num_envs"):
        Program([a, dataclasses.replace(a, num_envs=4)])
    with pytest.raises(ConfigError, match="as many distinct run directories"):
        Trainer.packed([a, a], [str(tmp_path / "a")] * 2)


def test_resumed_states_lower_to_the_fresh_program(tiny_run):
    """A resumed run must hit the compiled program (and the persistent compilation cache) of a fresh
    one: restored arrays and fresh states lower to the same training program."""
    from mjx_vcf.host import checkpoint
    from mjx_vcf.program.program import Program, committed

    run_dir, _ = tiny_run
    with open(os.path.join(run_dir, "config.json")) as f:
        program = Program((TrainConfig.from_dict(json.load(f)),))
    (states,), progress = committed(program.init_states(program.seed_keys()))
    _, tree, _ = checkpoint.restore_latest(
        run_dir, checkpoint.abstract({"states": states, "progress": progress})
    )
    fresh = program.run_rounds.lower((states,), progress, 1).as_text()
    resumed = program.run_rounds.lower((tree["states"],), tree["progress"], 1).as_text()
    assert fresh == resumed


def test_host_only_fields_leave_the_program_unchanged(tiny_run, tmp_path, monkeypatch):
    """Runs that differ only in the host loop's fields lower to one training program (so a process
    may share it: Program.shared); a device-side field makes a new one."""
    from mjx_vcf.host.trainer import Trainer
    from mjx_vcf.program.program import HOST_ONLY_FIELDS, Program, committed

    def lowered(config):
        program = Program((config,))
        states, progress = committed(program.init_states(program.seed_keys()))
        return program.run_rounds.lower(states, progress, 1).as_text()

    base = tiny_config(str(tmp_path / "a"))
    other = dataclasses.replace(
        base,
        out_dir=str(tmp_path / "b"),
        total_steps=800,
        eval_every=400,
        eval_episodes=2,
        checkpoint_every=400,
        keep_checkpoints=1,
        progress=True,
        tensorboard=True,
    )
    assert {
        f.name for f in dataclasses.fields(base) if getattr(base, f.name) != getattr(other, f.name)
    } == set(HOST_ONLY_FIELDS)
    assert lowered(base) == lowered(other)
    # One Program (with its compiled chunks) serves both runs in this process ...
    first = Trainer(tiny_config(str(tmp_path / "c")), str(tmp_path / "c"))
    assert Trainer(other, other.out_dir).program is first.program
    # ... but not a run with other physics threads, other seeds, or under a fault plan.
    assert Trainer(tiny_config(str(tmp_path / "d"), threads=1)).program is not first.program
    assert Program.shared((dataclasses.replace(base, seeds=(1,)),)) is not first.program
    monkeypatch.setenv("MJX_VCF_FAULT", "nan_reward@250")
    assert Program.shared((base,)) is not first.program


def test_the_training_program_is_lowered_before_the_first_evaluation(tiny_run):
    """Fresh or resumed, a run lowers its first chunk's program before anything else it traces:
    the persistent cache key depends on what the process traced before, so a resume (no
    evaluation at step 0) must lower in the fresh run's order to hit the fresh run's entry."""
    run_dir, _ = tiny_run
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    kinds = [r.get("event") if r["kind"] == "event" else r["kind"] for r in rows]
    assert kinds.index("compiled") < kinds.index("eval") and rows[kinds.index("eval")]["env_steps"] == 0


def test_deadline_stops_at_a_checkpoint_and_the_resumed_run_is_unchanged(tiny_run, tmp_path):
    """A deadline already passed: the run stops after its first chunk with a checkpoint there and
    no summary; resumed without one, every logged number equals the uninterrupted run's."""
    from mjx_vcf.host import checkpoint
    from mjx_vcf.host.trainer import Trainer

    full_dir, _ = tiny_run
    part_dir = str(tmp_path / "part")
    # Checkpoints every 400 steps, so the one at 200 is the deadline's own save.
    trainer = Trainer(tiny_config(part_dir, checkpoint_every=400), part_dir)
    out = trainer.run(deadline=time.time())
    assert trainer.stopped_at_deadline and out["stopped_at_deadline"] and out["env_steps_per_seed"] == 200
    assert not os.path.exists(os.path.join(part_dir, "summary.json"))
    assert checkpoint.steps(part_dir) == [2]  # round 2 = 200 env steps per seed
    with open(os.path.join(part_dir, "metrics.jsonl")) as f:
        assert sum('"event": "stopped"' in line for line in f) == 1
    resumed = Trainer(tiny_config(part_dir, checkpoint_every=400), part_dir)
    resumed.run(resume=True)
    assert not resumed.stopped_at_deadline
    assert _eval_rows(part_dir) == _eval_rows(full_dir)
    assert _train_rows(part_dir) == _train_rows(full_dir)
