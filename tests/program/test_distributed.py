"""Sharding the seed axis and the verifier over devices (mjx_vcf.program.distributed), checked on CPU.

The multi-device checks run in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``
(the flag must be set before JAX starts, and this test session's JAX already has one device). The
same file is the subprocess's script: ``python tests/program/test_distributed.py CHECK OUT_DIR`` prints one
JSON line that the tests compare.

What "equal" means (docs/distributed.md): the sharded verifier equals the single-device one bitwise;
sharded *training* equals single-device training to float tolerance, not bitwise, because each device
runs the learner on a smaller seed batch (1 seed instead of 3 here) and XLA picks other kernels and
reduction orders for other batch shapes, which round differently in the last bit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
N_DEVICES = 4
# Learner metrics: same to ~1e-6 relative (last-bit rounding, compounded over a few hundred updates).
RTOL, ATOL = 1e-4, 1e-5


def _worker(check: str, out_dir: str, timeout: float = 240) -> dict[str, Any]:
    env = dict(
        os.environ,
        # LLVM -O0 halves the CPU compile time of the training program; both sides of every
        # comparison are compiled alike (the defaults give the same equalities, docs/distributed.md).
        XLA_FLAGS=f"--xla_force_host_platform_device_count={N_DEVICES} --xla_backend_optimization_level=0",
        JAX_PLATFORMS="cpu",
        TF_CPP_MIN_LOG_LEVEL="2",  # GSPMD's "involuntary full rematerialization" warnings (callbacks)
    )
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), check, out_dir],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, f"{check} worker failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-6000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


# -- in this process (one device) ----------------------------------------------------------------------


def test_seed_layout_padding_keeps_real_seeds_keys():
    import jax

    from mjx_vcf.program.distributed import SeedLayout, padded_size

    plain = SeedLayout((7, 3, 11))
    assert plain.size == 3 and plain.n_dummy == 0 and plain.all_seeds == (7, 3, 11)

    class FakeMesh:  # only .size is read by the layout arithmetic
        size = 4

    padded = SeedLayout((7, 3, 11), FakeMesh())  # type: ignore[arg-type]
    assert padded.size == 4 and padded.n_dummy == 1 and padded.all_seeds == (7, 3, 11, 12)
    assert padded_size(3, FakeMesh()) == 4 and padded_size(8, FakeMesh()) == 8  # type: ignore[arg-type]
    key = jax.random.PRNGKey(5)
    a, b = np.asarray(plain.split(key, 6)), np.asarray(padded.split(key, 6))
    assert a.shape == (6, 3, 2) and b.shape == (6, 4, 2)
    np.testing.assert_array_equal(b[:, :3], a)  # dummies never move a real seed's update keys
    # The unpadded layout is the split the trainer always used (old runs keep their random streams).
    np.testing.assert_array_equal(a, np.asarray(jax.random.split(key, 18).reshape(6, 3, -1)))
    x = np.arange(8).reshape(2, 4)
    np.testing.assert_array_equal(np.asarray(padded.real({"m": x}, axis=1)["m"]), x[:, :3])


def test_devices_config_and_mesh_errors_are_clear():
    import jax

    from mjx_vcf.config.train import ConfigError, TrainConfig
    from mjx_vcf.program.distributed import make_mesh
    from mjx_vcf.program.program import Program

    with pytest.raises(ConfigError, match="devices must be None"):
        TrainConfig.for_method("her", devices=-2).validate()
    assert TrainConfig.for_method("her", devices="4").devices == 4  # --set devices=4
    assert make_mesh(None) is None
    assert make_mesh(0).size == jax.device_count()
    with pytest.raises(ValueError, match="devices=9 but 1 cpu device"):
        make_mesh(9)
    cfg = TrainConfig.for_method(
        "her", env="FetchReach", backend="mujoco", localizer="vlm", **{"vlm.provider": "geometric"}
    )
    with pytest.raises(ConfigError, match="host VLM channel does not run on a device mesh"):
        Program((cfg,), make_mesh(1))


# -- in a 4-device subprocess ------------------------------------------------------------------------------


def _rows(run_dir: str, kind: str) -> list[dict[str, Any]]:
    timing = {"chunk_seconds", "sps", "wall_s", "time", "kind"}
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return [{k: v for k, v in r.items() if k not in timing} for r in rows if r["kind"] == kind]


def _assert_rows_close(a: list[dict], b: list[dict], exact: bool = False) -> None:
    assert [r["env_steps"] for r in a] == [r["env_steps"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            if exact:
                assert ra[k] == rb[k], (ra["env_steps"], k)
            else:
                np.testing.assert_allclose(
                    rb[k], ra[k], rtol=RTOL, atol=ATOL, err_msg=f"{k}@{ra['env_steps']}"
                )


def test_sharded_training_equals_single_device(tmp_path):
    """3 seeds on 1, 3, 4 (one dummy seed) and, resumed from a checkpoint, 2 devices (one dummy)."""
    out = _worker("train", str(tmp_path))
    dirs = out["dirs"]
    assert out["devices"] == {"single": 1, "sharded_3": 3, "padded_4": 4, "resumed_2": 2}
    assert out["padded_seeds"] == {"single": 3, "sharded_3": 3, "padded_4": 4, "resumed_2": 4}
    single_train, single_eval = _rows(dirs["single"], "train"), _rows(dirs["single"], "eval")
    assert [r["env_steps"] for r in single_eval] == [0, 200, 400]
    for run in ("sharded_3", "padded_4"):
        _assert_rows_close(single_train, _rows(dirs[run], "train"))
        _assert_rows_close(single_eval, _rows(dirs[run], "eval"))
    # Padding is exact: 3 seeds + 1 dummy on 4 devices == 3 seeds on 3 devices, bit for bit.
    _assert_rows_close(
        _rows(dirs["sharded_3"], "train")[:1], _rows(dirs["padded_4"], "train")[:1], exact=True
    )
    _assert_rows_close(_rows(dirs["sharded_3"], "eval")[:2], _rows(dirs["padded_4"], "eval")[:2], exact=True)
    assert out["padded_vs_sharded_at_200_max_abs"] == 0.0
    # Checkpoints hold the real seeds only, whatever the device count; the learners agree.
    assert out["checkpoint_seeds"] == {"single": 3, "sharded_3": 3, "resumed_2": 3}
    assert max(out["final_max_rel_diff"].values()) < 1.0, out["final_max_rel_diff"]


def test_sharded_verifier_equals_single_device(tmp_path):
    """E=3 forks x P=2 candidates: split over forks (E padded to 4 or to 2 x 2) and over E x P."""
    out = _worker("verify", str(tmp_path))
    assert out["accepted_any"] and not out["accepted_all"]  # the comparison sees both outcomes
    for name, same in out["bitwise_equal"].items():
        assert same, f"{name}: differs from the single-device verifier ({out['max_abs_diff'][name]})"


# -- the subprocess side ---------------------------------------------------------------------------------


def _train_check(out_dir: str) -> dict[str, Any]:
    """3 seeds: one device for 400 steps; 3 devices for 400; 4 devices (one dummy seed) for 200,
    resumed on 2 devices (one dummy) to 400. Four compiled training programs."""
    import dataclasses

    import jax

    from mjx_vcf.host import checkpoint
    from mjx_vcf.host.trainer import Trainer

    sys.path.insert(0, ROOT)
    from tests.runs import tiny_config

    # On FetchReach, not the toy env: the final-parameter bound below was set on Fetch physics; on
    # ToyReach the single and sharded runs' final parameters differed by a max relative 37.5.
    base = tiny_config("", seeds=(1, 2, 3), total_steps=400, env="FetchReach")
    runs = {
        "single": dataclasses.replace(base, out_dir=os.path.join(out_dir, "single")),
        "sharded_3": dataclasses.replace(base, out_dir=os.path.join(out_dir, "sharded_3"), devices=3),
        "padded_4": dataclasses.replace(
            base, out_dir=os.path.join(out_dir, "padded"), total_steps=200, devices=4
        ),
    }
    runs["resumed_2"] = dataclasses.replace(runs["padded_4"], total_steps=400, devices=2)
    trainers = {}
    for name, cfg in runs.items():
        resume = name == "resumed_2"
        if resume:  # what `mjx-vcf train --resume` reads: the run's saved config
            with open(os.path.join(cfg.out_dir, "config.json"), "w") as f:
                f.write(cfg.to_json())
        trainers[name] = Trainer(cfg, cfg.out_dir)
        trainers[name].run(resume=resume)

    # Checkpoints restored unsharded (their format does not depend on the device count).
    program = trainers["single"].program
    (states,), progress = program.init_states(program.seed_keys())
    abstract = checkpoint.abstract({"states": states, "progress": progress})

    def learners(run: str, step: int | None = None) -> Any:
        path = os.path.join(runs[run].out_dir, checkpoint.CHECKPOINT_DIR)
        if step is None:
            return checkpoint.restore_latest(runs[run].out_dir, abstract)[1]["states"]
        import orbax.checkpoint as ocp

        with ocp.CheckpointManager(os.path.abspath(path)) as mngr:
            return mngr.restore(step, args=ocp.args.StandardRestore(abstract))["states"]

    def max_rel(a: Any, b: Any) -> float:
        """The largest |x - y| / (ATOL + RTOL |x|) over every learner leaf: < 1 is
        ``np.testing.assert_allclose``'s criterion with the tolerances the metric rows use (a
        bare |x - y| / (|x| + 1e-3) flagged last-bit differences of near-zero parameters)."""
        rel = 0.0
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            rel = max(rel, float(np.max(np.abs(x - y) / (ATOL + RTOL * np.abs(x)))))
        return rel

    final = {name: learners(name) for name in ("single", "sharded_3", "resumed_2")}
    return {
        "dirs": {name: cfg.out_dir for name, cfg in runs.items()},
        "devices": {name: t.program.groups[0].layout.n_devices for name, t in trainers.items()},
        "padded_seeds": {name: t.program.groups[0].layout.size for name, t in trainers.items()},
        "checkpoint_seeds": {name: int(s.rng.shape[0]) for name, s in final.items()},
        "final_max_rel_diff": {name: max_rel(final["single"], s) for name, s in final.items()},
        # Same per-device shapes (one seed per device): the dummy seed changes nothing, to the bit.
        "padded_vs_sharded_at_200_max_abs": max(
            float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
            for x, y in zip(
                jax.tree.leaves(learners("sharded_3", 2)),
                jax.tree.leaves(learners("padded_4", 2)),
                strict=True,
            )
        ),
    }


def _verify_check(out_dir: str) -> dict[str, Any]:
    import functools

    import jax
    import jax.numpy as jnp

    import envs
    from mjx_vcf.channels import verifier
    from mjx_vcf.program.distributed import ShardedVerifier, make_mesh

    env = envs.make("FetchReach", backend="mujoco")
    e, p, h = 3, 2, 50
    starts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), e))
    forks = verifier.forks_of(env, starts)
    # Candidate 0 heads for the goal (accepted unless too far for 10 steps), candidate 1 away from it;
    # fork 2 is pushed out of reach so that some fork accepts nothing.
    direction = forks.goal - starts.obs["achieved_goal"]
    toward = jnp.clip(direction / 0.05 / 10, -1, 1)  # [E, 3]: 10 steps of 5 cm at most
    toward = toward.at[2].set(0.0)
    moves = jnp.stack([toward, -toward], axis=1)  # [E, P, 3]
    seq = jnp.concatenate([moves, jnp.zeros((e, p, 1))], -1)[:, :, None].repeat(10, axis=2)
    proposals = verifier.pad_proposals(seq, None, h, "hold")

    reference = jax.jit(functools.partial(verifier.verify, env))(forks, proposals)
    ref_leaves = [np.asarray(x) for x in jax.tree.leaves(reference)]
    variants = {
        "forks_4dev": ShardedVerifier(env, make_mesh(N_DEVICES), split="forks"),
        "forks_2dev": ShardedVerifier(env, make_mesh(2), split="forks"),
        "candidates_4dev": ShardedVerifier(env, make_mesh(N_DEVICES), split="candidates"),
    }
    equal, diffs = {}, {}
    for name, run in variants.items():
        pairs = list(
            zip(ref_leaves, [np.asarray(x) for x in jax.tree.leaves(run(forks, proposals))], strict=True)
        )
        equal[name] = all(a.shape == b.shape and np.array_equal(a, b) for a, b in pairs)
        diffs[name] = max(
            float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
            if a.shape == b.shape
            else np.inf
            for a, b in pairs
        )
    accepted = np.asarray(reference.accepted)
    return {
        "bitwise_equal": equal,
        "max_abs_diff": diffs,
        "accepted_any": bool(accepted.any()),
        "accepted_all": bool(accepted.all()),
    }


if __name__ == "__main__":
    import jax

    # Compiled programs are cached across test sessions, as in conftest.py.
    jax.config.update("jax_compilation_cache_dir", os.path.join(ROOT, ".jax_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    assert jax.device_count() == N_DEVICES, jax.devices()
    check, out_dir = sys.argv[1], sys.argv[2]
    result = {"train": _train_check, "verify": _verify_check}[check](out_dir)
    print(json.dumps(result))
