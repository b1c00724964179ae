"""The CLI answers help and rejects a bad config without importing JAX or MuJoCo: the run config
and its sub-configs, the task registry and the parser are JAX-free, and the trainer (with JAX) is
imported only once a run is about to be built.

Each case runs ``python -m mjx_vcf ARGS`` (``runpy``, as ``-m`` does) in a child process that then
reports which heavy modules it imported. And a run of a method without a VLM trains in a child
where the VLM SDK and its HTTP clients cannot be imported at all (a GPU host with only the physics
and learning packages): the providers are loaded only by a run that calls a VLM."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.reliability.conftest import rel_config
from tests.reliability.harness import FAST_COMPILE, child_env, write_run_config

HEAVY = ("jax", "jaxlib", "mujoco", "flax")

CHILD = """
import json, runpy, sys
for m in BLOCKED:
    sys.modules[m] = None  # any import of it now raises ImportError


def unimportable(name):
    try:
        __import__(name)
    except ImportError:
        return True
    return False


blocked = [m for m in BLOCKED if unimportable(m)]
sys.argv = ["mjx-vcf", *json.loads(sys.argv[1])]
try:
    runpy.run_module("mjx_vcf", run_name="__main__", alter_sys=True)
    code = 0
except SystemExit as e:
    code = e.code
loaded = [m for m in WATCH if sys.modules.get(m) is not None]
print(json.dumps({"rc": code, "blocked": blocked, "loaded": loaded}))
"""
"""``python -m mjx_vcf ARGV`` with the modules ``BLOCKED`` made unimportable; it reports its exit
status, which of ``BLOCKED`` it could not import before the run (all of them, or blocking failed)
and which of ``WATCH`` it imported."""

CASES = {
    "--help": (["--help"], 0),
    "train --help": (["train", "--help"], 0),
    "unknown field": (["train", "--env", "FetchPush", "--set", "bad=1"], 2),
    "invalid values": (["train", "--env", "FetchPush", "--num-envs", "0", "--set", "sac.gamma=2"], 2),
    "unknown provider": (["train", "--method", "verified-cf", "--set", "vlm.provider=gpt-17"], 2),
    "grid --help": (["grid", "--help"], 0),
    "report --help": (["report", "--help"], 0),
}


def _child(
    argv: list[str],
    watch: tuple[str, ...] = HEAVY,
    blocked: tuple[str, ...] = (),
    env: dict[str, str] | None = None,
    timeout: float = 120,
    cwd: Path | None = None,
) -> tuple[dict, str]:
    """Run :data:`CHILD` (``env``: :func:`child_env` unless given); its report and its stderr."""
    code = f"BLOCKED = {blocked!r}\nWATCH = {watch!r}\n{CHILD}"
    proc = subprocess.run(
        [sys.executable, "-c", code, json.dumps(argv)],
        env=child_env() if env is None else env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


@pytest.mark.parametrize("case", list(CASES))
def test_cli_answers_without_importing_jax(case):
    argv, rc = CASES[case]
    report, stderr = _child(argv)
    assert report["rc"] == rc, stderr
    assert report["loaded"] == [], f"{case} imported {report['loaded']}"
    if rc == 2:
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("mjx-vcf: error: "), stderr


def test_invalid_values_are_named_together():
    """Every invalid value in one line (``problems()`` of the config and its sub-configs)."""
    _, stderr = _child(CASES["invalid values"][0])
    assert "num_envs must be > 0, got 0" in stderr and "sac.gamma must be in (0, 1), got 2.0" in stderr


def test_config_modules_import_no_jax():
    """The run config, every sub-config module, the replay package and the task registry."""
    modules = (
        "mjx_vcf.config.train",
        "mjx_vcf.config.counterfactual",
        "mjx_vcf.learner.replay",
        "mjx_vcf.config.her",
        "mjx_vcf.config.sampler",
        "mjx_vcf.config.vlm",
        "envs",
        "envs.tasks",
    )
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], env=child_env(), capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]", proc.stdout


VLM_SDK = ("anthropic", "httpx2", "httpcore2")


def test_a_run_without_a_vlm_trains_without_the_vlm_sdk(tmp_path):
    run_dir = tmp_path / "run"
    write_run_config(run_dir, rel_config(run_dir, total_steps=400))
    argv = ["train", "--resume", str(run_dir)]
    report, stderr = _child(
        argv, watch=VLM_SDK, blocked=VLM_SDK, env=child_env(**FAST_COMPILE), timeout=240, cwd=tmp_path
    )
    assert report["blocked"] == list(VLM_SDK), "the child could still import the SDK"
    assert report["rc"] == 0, stderr[-3000:]
    assert report["loaded"] == []
    assert json.loads((run_dir / "summary.json").read_text())["env_steps_per_seed"] == 400
