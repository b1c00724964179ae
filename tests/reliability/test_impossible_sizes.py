"""Impossible sizes are refused before anything is allocated or compiled: one line with the
estimate and the memory there is, exit 2, under a real address-space limit (``setrlimit``) in a
child process, in seconds instead of a hang or an out-of-memory traceback after compiling."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time

import pytest

from mjx_vcf.config import memory
from tests.runs import fetch_tiny_config as tiny_config

LIMIT = 4 * 1024**3
"""The child's address-space limit (``ulimit -v 4G``): JAX and the trainer load in about 1 GiB."""

CHILD = """
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
from mjx_vcf.cli import main
sys.exit(main(sys.argv[1:]))
"""

SIZES = {
    "--replay-capacity 2000000000": ["--replay-capacity", "2000000000"],
    "sac.hidden=100000,100000": ["--set", "sac.hidden=100000,100000"],
    "1,000 seeds": ["--seeds", ",".join(str(s) for s in range(1000))],
    "eval_episodes=1e9": ["--set", "eval_episodes=1e9"],
}


@pytest.mark.parametrize("case", list(SIZES))
def test_an_impossible_size_is_refused_at_once_under_a_memory_limit(case, tmp_path) -> None:
    out = tmp_path / "run"
    argv = ["train", "--env", "FetchReach", "--backend", "mujoco", "--out", str(out), *SIZES[case]]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", CHILD.format(limit=LIMIT), *argv],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )
    elapsed = time.monotonic() - t0
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and proc.stdout == "", (proc.returncode, proc.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("mjx-vcf: error: this run needs at least "), lines
    assert "address-space limit 4.0 GiB (ulimit -v)" in lines[0], lines[0]
    assert elapsed < 60, elapsed  # interpreter + JAX import; nothing compiled or allocated
    assert not out.exists()


def test_the_estimate_counts_each_part() -> None:
    """Hand computation for the tiny run (FetchReach: 10-dim observations, T = 50)."""
    c = tiny_config("/tmp/unused")
    e = memory.estimate(c)
    episodes = c.replay_capacity // 50
    per_episode = 51 * (10 + 3) + 3 + 50 * 4 + 4
    assert e.replay == 2 * 4 * episodes * per_episode  # 2 seeds, uniform sampler: no trees
    actor = (13 * 32 + 32) + (32 * 32 + 32) + (32 * 8 + 8)
    critic = 2 * ((17 * 32 + 32) + (32 * 32 + 32) + (32 * 1 + 1))
    assert e.networks == 2 * 4 * (3 * actor + 4 * critic + 2 * 3 * 32 * 64)
    widest = max(c.num_envs, c.eval_episodes, 2 * c.cf.forks_per_round * c.cf.candidates)
    assert e.env_batch == 2 * widest * (memory.ENV_STATE_BYTES + 4 * (51 * 13 + 50 * 4))
    per = dataclasses.replace(c, sampler=dataclasses.replace(c.sampler, kind="per"))
    assert memory.estimate(per).replay == e.replay + 2 * 4 * 4 * c.replay_capacity
    assert memory.memory_problem(e, e.total, "free") is None
    line = memory.memory_problem(e, e.total - 1, "free on cuda:0")
    assert line is not None and "free on cuda:0" in line and memory.format_bytes(e.total) in line
